"""``abcrl envs [--env SIMULATOR | --check SIMULATOR [JOB.toml]]``: the simulators, their
parameters, θ* and default prior; or one simulator's contract check (abcrl.envs.contract)."""

from __future__ import annotations

import argparse
import sys

from abcrl import envs
from abcrl.cli.options import simulator
from abcrl.envs import contract
from abcrl.files.jobfile import JobFile, check_model, load_job
from abcrl.priors import Prior


def add(sub) -> None:
    p = sub.add_parser(
        "envs",
        help="the simulators: parameters, θ* and default prior",
        description="Without --env: the built-in simulators and the installed entry points. "
        "With --env: that simulator (a module:Class is imported to describe it).",
    )
    p.add_argument("--env", type=simulator, metavar="SIMULATOR", help="describe this one")
    p.add_argument(
        "--check",
        type=simulator,
        metavar="SIMULATOR",
        help="check this simulator's contract (shapes, finite outputs, rewards in range, "
        "determinism, each θ component changing something); exit 2 with one line if broken",
    )
    p.add_argument(
        "job",
        nargs="?",
        metavar="JOB.toml",
        help="with --check or --env: the job file whose [gymnasium] table (and, with "
        "--check, prior) to use",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.job is not None and args.check is None and args.env is None:
        print(
            "abcrl envs: JOB.toml goes with --check SIMULATOR or --env SIMULATOR", file=sys.stderr
        )
        return 2
    if args.check is not None:
        try:
            sim, prior = _to_check(args.check, args.job)
            print("\n".join(contract.check(sim, prior).lines(sim)))
            for name, follow in getattr(sim, "derived", dict)().items():  # gymnasium's
                if follow:
                    print(f"  {name}: the constructor derives {', '.join(follow)} from it")
            if hasattr(sim, "stepping"):  # gymnasium's: vectorised or row by row, and why
                print(f"  stepping: {sim.stepping}")
        except (ValueError, ImportError) as exc:
            print(f"abcrl envs: {exc}", file=sys.stderr)
            return 2
        return 0
    if args.env is not None:
        try:
            print(describe(_with_job(args.env, args.job)[0]))
        except (ValueError, ImportError) as exc:
            print(f"abcrl envs: {exc}", file=sys.stderr)
            return 2
        return 0
    for name in envs.names():
        print(describe(envs.make(name)))
    for name, path in sorted(envs.entry_points().items()):
        print(f"{name}: entry point {path} (abcrl envs --env {name} describes it)")
    return 0


def _with_job(name: str, job_path: str | None) -> tuple[envs.Simulator, JobFile | None]:
    """The simulator, made with the job file's [gymnasium] table if one is given."""
    if job_path is None:
        return envs.make(name), None
    job = load_job(job_path)
    if job.simulator != name:
        raise ValueError(f"{job_path} is a job of simulator {job.simulator!r}, not {name!r}")
    return envs.make(name, config=job.simulator_config), job


def _to_check(name: str, job_path: str | None) -> tuple[envs.Simulator, Prior | None]:
    """The simulator and prior to check: the job file's [gymnasium] table and prior, judged
    as solve judges the job's model (a prior that can draw invalid models, say)."""
    sim, job = _with_job(name, job_path)
    if job is None:
        return sim, None
    return sim, check_model(sim, job.prior, job.settings, job_path)


def describe(sim: envs.Simulator) -> str:
    """The simulator's actions, state, and per parameter θ* and default prior."""
    spec = sim.default_prior().to_spec()
    if spec["kind"] == "box":
        priors = [f"U({a:g}, {b:g})" for a, b in zip(spec["low"], spec["high"], strict=True)]
    else:
        priors = [
            f"{p['dist']}({', '.join(f'{k}={v:g}' for k, v in p['args'].items())})"
            for p in spec["params"]
        ]
    lines = [f"{sim.name}: {sim.n_actions} actions, state ({', '.join(sim.state_names)})"]
    for p, t, prior in zip(sim.param_names, sim.theta_star, priors, strict=True):
        lines.append(f"  {p:8s} θ*={t:<8g} prior {prior}")
    return "\n".join(lines)
