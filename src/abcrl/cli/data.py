"""``abcrl data generate|check|join``: draw a logged history, validate and summarise one, or
append logs to each other."""

from __future__ import annotations

import argparse
import json
import sys
import zipfile
from pathlib import Path

import numpy as np

from abcrl import envs
from abcrl.cli.options import number, positive_int, seed, simulator
from abcrl.envs import contract
from abcrl.files.datafile import (
    DataFileError,
    check_policy,
    load_history,
    save_history,
    steps_compared,
)
from abcrl.files.outdir import npz_fields, policy_from_npz
from abcrl.history import join
from abcrl.limits import check_data_size
from abcrl.policies import EpsilonGreedyPolicy, Policy, policy_from_dict
from abcrl.sequential import SolveSettings, observe


def add(sub) -> None:
    p = sub.add_parser("data", help="logged histories: generate one, check one, join them")
    data = p.add_subparsers(dest="data", required=True, metavar="ACTION")
    p = data.add_parser(
        "generate",
        help="episodes of the real environment under a policy, written as a history",
        description="N_dat episodes at θ* of the uniformly random policy (or of --policy), "
        "seeded as abcrl solve --seed S draws its data, written in the format the suffix names "
        "(.npz or .jsonl; docs/data-format.md).",
    )
    p.add_argument("--env", required=True, type=simulator, metavar="SIMULATOR")
    p.add_argument("--ndat", type=positive_int, required=True, help="episodes")
    p.add_argument("--seed", type=seed, default=0, help="as solve --seed draws it (default 0)")
    p.add_argument("--out", required=True, metavar="FILE", help="FILE.npz or FILE.jsonl")
    p.add_argument(
        "--policy",
        metavar="FILE",
        help="log this policy instead of the random one: a policy.npz that solve/run --out "
        "wrote, or a JSON policy (docs/data-format.md)",
    )
    p.add_argument(
        "--policy-epsilon",
        type=number(low=0, high=1),
        metavar="X",
        help="with --policy: take a uniformly random action with probability X (ε-greedy)",
    )
    p.set_defaults(func=generate)
    p = data.add_parser(
        "check",
        help="validate a history and summarise it",
        description="Validate FILE against the simulator's state dimensions and actions; print "
        "its episodes, lengths and mean discounted utility. A malformed file exits 2.",
    )
    p.add_argument("file", metavar="FILE")
    p.add_argument("--env", required=True, type=simulator, metavar="SIMULATOR")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=check)
    p = data.add_parser(
        "join",
        help="append logs: one history of all their episodes, each with its policy",
        description="The episodes of FILE… in order, as one history with each episode's policy "
        "(a policy in several files is listed once): a round's episodes appended to the log so "
        "far (docs/online.md). Each file is checked against the simulator first.",
    )
    p.add_argument("files", nargs="+", metavar="FILE")
    p.add_argument("--env", required=True, type=simulator, metavar="SIMULATOR")
    p.add_argument("--out", required=True, metavar="FILE", help="FILE.npz or FILE.jsonl")
    p.set_defaults(func=join_logs)


def generate(args: argparse.Namespace) -> int:
    sim = _simulator(args, "generate")
    if sim is None:
        return 2
    defaults = SolveSettings()
    out = Path(args.out)
    if out.suffix not in (".npz", ".jsonl"):
        print(f"abcrl data generate: {out}: suffix must be .npz or .jsonl", file=sys.stderr)
        return 2
    try:
        check_data_size(n_dat=args.ndat, horizon=defaults.horizon)
        policy = _policy(args, sim)
        if sim.param_names:  # as solve checks it (a gymnasium env taken as it is has none)
            contract.check(sim)
        episodes = observe(sim, args.ndat, args.seed, horizon=defaults.horizon,
                           gamma=defaults.gamma, policy=policy)  # fmt: skip
    except ValueError as exc:  # the contract, a simulator's or policy's error (one line)
        print(f"abcrl data generate: {exc}", file=sys.stderr)
        return 2
    try:
        save_history(out, episodes)
        load_history(out, sim, gamma=defaults.gamma)  # what data check and a job would say
    except OSError as exc:
        print(f"abcrl data generate: cannot write {out}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    except DataFileError as exc:  # e.g. NaN states at θ*, which the contract's rows missed
        out.unlink(missing_ok=True)
        print(f"abcrl data generate: the episodes drawn are not a valid log, so {out} is "
              f"not written: {exc}", file=sys.stderr)  # fmt: skip
        return 2
    kind = episodes.policies[0].to_dict()["kind"]
    print(
        f"{out}: {args.ndat} episodes of {sim.name} (policy: {kind}), "
        f"Û_dat = {episodes.utility.mean():.4f}"
    )
    return 0


def _policy(args: argparse.Namespace, sim) -> Policy | None:
    """The --policy to log (ValueError naming the file and the problem), ε-greedy with
    --policy-epsilon; None for the random one."""
    if args.policy is None:
        if args.policy_epsilon is not None:
            raise ValueError("--policy-epsilon mixes a --policy with random actions: give --policy")
        return None
    path = Path(args.policy)
    try:
        if path.suffix == ".npz":
            policy = _policy_npz(path)
        elif path.suffix == ".json":
            try:
                d = json.loads(path.read_text())
            except json.JSONDecodeError as exc:
                raise ValueError(f"not JSON ({exc.msg}, line {exc.lineno})") from None
            except RecursionError:
                raise ValueError("nested too deep to be a policy") from None
            policy = policy_from_dict(d)
        else:
            raise ValueError("must be a policy.npz (from --out) or a .json policy")
        check_policy(policy, sim)
    except OSError as exc:
        raise ValueError(f"--policy {path}: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise ValueError(f"--policy {path}: {exc}") from None
    if args.policy_epsilon is not None:
        policy = EpsilonGreedyPolicy(policy, args.policy_epsilon)
    return policy


def _policy_npz(path: Path) -> Policy:
    """A policy.npz as --out writes it (ValueError saying what is missing or wrong)."""
    try:
        z = np.load(path, allow_pickle=False)
    except (ValueError, OSError, zipfile.BadZipFile, EOFError):
        raise ValueError(
            "not an npz file (a policy.npz holds low, high and k, weights or cells, q)"
        ) from None
    with z:
        missing = [k for k in npz_fields(z.files) if k not in z.files]
        if missing:
            raise ValueError(
                f"no array {missing[0]!r}: a policy.npz holds low, high and k, weights "
                "(LSPI's), cells, q (value iteration's) or n_actions, inputs, roots, nodes "
                "(FQI's)"
            )
        try:
            return policy_from_npz({k: z[k] for k in z.files})
        except (TypeError, ValueError) as exc:
            raise ValueError(f"its arrays are not a policy: {exc}") from None


def check(args: argparse.Namespace) -> int:
    sim = _simulator(args, "check")
    if sim is None:
        return 2
    gamma, horizon = SolveSettings().gamma, SolveSettings().horizon
    try:
        episodes = load_history(args.file, sim, gamma=gamma)
    except DataFileError as exc:
        print(f"abcrl data check: {exc}", file=sys.stderr)
        return 2
    length = episodes.length
    try:  # what a job would compare them with: H, or the step count they were cut at
        job_steps = steps_compared(episodes, horizon)
    except ValueError as exc:
        print(f"abcrl data check: {args.file}: {exc}", file=sys.stderr)
        return 2
    per_policy = [
        {"policy": p.to_dict()["kind"], "episodes": int(np.sum(episodes.policy == i))}
        for i, p in enumerate(episodes.policies)
    ]
    report = {
        "file": args.file,
        "env": sim.name,
        "episodes": int(length.size),
        "terminal": int(episodes.terminated.sum()),
        "steps": int(length.sum()),
        "length": {
            "min": int(length.min()),
            "median": float(np.median(length)),
            "max": int(length.max()),
        },
        "mean_utility": float(episodes.utility.mean()),
        "gamma": gamma,
        "horizon": horizon,
        "longer_than_horizon": int(np.sum(length > horizon)),  # a job cuts them at H
        "abc_horizon": job_steps,
        "policies": per_policy,
    }
    if report["longer_than_horizon"]:  # what a job's Û_dat is: those episodes cut at H
        cut = load_history(args.file, sim, gamma=gamma, horizon=horizon)
        report["job_mean_utility"] = float(cut.utility.mean())
    if args.json:
        print(json.dumps(report))
    else:
        print(
            f"{args.file}: {report['episodes']} episodes of {sim.name} ({report['terminal']} ended "
            f"in the environment), {report['steps']} steps, lengths {length.min()}–"
            f"{length.max()} (median {np.median(length):g}), mean discounted utility "
            f"Û_dat = {report['mean_utility']:.4f} (γ = {gamma}); episodes per policy: "
            + ", ".join(f"{p['episodes']} {p['policy']}" for p in per_policy)
        )
        if job_steps < horizon:
            print(
                f"{args.file}: its episodes are cut at {job_steps} steps, not terminal: a job "
                f"simulates {job_steps}-step episodes to compare with them"
            )
        if report["longer_than_horizon"]:
            print(
                f"{args.file}: {report['longer_than_horizon']} episode(s) longer than the "
                f"horizon H = {horizon} steps (γ = {gamma}); a job uses their first {horizon}, "
                f"not terminal, and sees Û_dat = {report['job_mean_utility']:.4f}"
            )
    return 0


def join_logs(args: argparse.Namespace) -> int:
    sim = _simulator(args, "join")
    if sim is None:
        return 2
    gamma = SolveSettings().gamma
    try:
        parts = [load_history(f, sim, gamma=gamma) for f in args.files]
        joined = join(parts)
        check_data_size(n_dat=int(joined.utility.size), horizon=SolveSettings().horizon)
        try:  # each file may be whole alone, and the two cut at different lengths
            steps_compared(joined, SolveSettings().horizon)
        except ValueError as exc:
            raise ValueError(f"the joined log: {exc}") from None
        save_history(args.out, joined)
    except ValueError as exc:  # a bad file, a bad suffix, too many episodes
        print(f"abcrl data join: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"abcrl data join: cannot write {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    n = len(joined.policies)
    print(f"{args.out}: {joined.utility.size} episodes of {n} polic{'y' if n == 1 else 'ies'}")
    return 0


def _simulator(args: argparse.Namespace, command: str):
    """The --env simulator, or None after one line on stderr saying why it cannot be made.

    A log's checks need the state and the actions, not θ: a gymnasium environment is
    taken with its own constants (no [gymnasium] table needed here)."""
    config = {"params": []} if args.env.startswith(envs.GYM_PREFIX) else None
    try:
        return envs.make(args.env, config=config)
    except (ValueError, ImportError) as exc:  # not importable, not a simulator, not allowed
        print(f"abcrl data {command}: --env {args.env}: {exc}", file=sys.stderr)
        return None
