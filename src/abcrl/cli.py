"""The ``abcrl`` command line: argument parsing and printing only.

Usage errors exit with code 2 and a message that names the value and what is
allowed (argparse's convention); a run that fails for other reasons exits 1.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from abcrl import envs
from abcrl.envs.valid import InvalidTheta
from abcrl.lspi import LspiSettings
from abcrl.rejection import AbcSettings, NoModelAccepted
from abcrl.solve import SolveSettings, posterior_shortfall, solve
from abcrl.statistics import STATISTICS
from abcrl.tickets import check_model_work


def _integer_at_least(lo: int, what: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
        if value < lo:
            raise argparse.ArgumentTypeError(f"must be {what} (≥ {lo}), got {text!r}")
        return value

    return parse


_positive_int = _integer_at_least(1, "a positive integer")
_count = _integer_at_least(0, "a non-negative integer")
_two_or_more = _integer_at_least(2, "an integer ≥ 2")


def _checked(parse, check):
    """``parse``, then ``check(value)`` from abcrl.limits; its ValueError is the usage error."""

    def parse_and_check(text: str):
        value = parse(text)
        try:
            check(value)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
        return value

    return parse_and_check


def _seed(text: str) -> int:
    from abcrl.seeding import check_seed

    return _checked(_count, check_seed)(text)


def workers(role: str):
    """A parser for a number of local processes of one role, capped per core."""
    from abcrl.limits import check_local_workers

    return _checked(_positive_int, lambda n: check_local_workers(role, n))


def _int_list(text: str) -> list[int]:
    parts = [t.strip() for t in text.split(",") if t.strip()]
    if not parts:
        raise argparse.ArgumentTypeError(
            f"must be a comma-separated list of integers, got {text!r}"
        )
    return [_positive_int(t) for t in parts]


def _float_list(text: str) -> list[float]:
    parts = [t.strip() for t in text.split(",") if t.strip()]
    if not parts:
        raise argparse.ArgumentTypeError(f"must be comma-separated numbers > 0, got {text!r}")
    return [_positive_float(t) for t in parts]


def _statistic_list(text: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [n for n in names if n not in STATISTICS]
    if not names or bad:
        raise argparse.ArgumentTypeError(
            f"must be {' or '.join(STATISTICS)} (comma-separated), got {text!r}"
        )
    return names


def _number_where(ok, what: str, note: str = ""):
    """A float parser: anything that is not a finite number satisfying ``ok`` is refused."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not (math.isfinite(value) and ok(value)):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}{note}")
        return value

    return parse


_seconds = _number_where(lambda v: v > 0, "a number of seconds > 0")


def _timeout(text: str) -> float:
    from abcrl.limits import check_timeout

    return _checked(_seconds, lambda v: check_timeout("a timeout", v))(text)


_positive_float = _number_where(
    lambda v: v > 0, "a finite number > 0", " (a threshold ≤ 0 never doubles into a positive one)"
)
_probability = _number_where(lambda v: 0.0 < v < 1.0, "in the open interval (0, 1)")


def _simulator(text: str) -> str:
    """A registered name, an entry point or ``package.module:Class`` (checked, not imported)."""
    try:
        envs.resolve(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _add_experiment_options(p: argparse.ArgumentParser, *, ndat_required: bool = True) -> None:
    defaults = SolveSettings()
    abc = AbcSettings()
    p.add_argument("job", nargs="?", metavar="JOB.toml", help="a job file (docs/job-files.md)")
    p.add_argument(
        "--env",
        required=ndat_required,
        type=_simulator,
        metavar="SIMULATOR",
        help=f"{', '.join(envs.names())}, package.module:Class, or an abcrl.simulators entry point",
    )
    p.add_argument(
        "--ndat", type=_positive_int, required=ndat_required, help="observed episodes N_dat"
    )
    if not ndat_required:
        p.add_argument(
            "--data",
            metavar="FILE",
            help="logged history (.npz or .jsonl, see docs/data-format.md) instead of --ndat",
        )
    p.add_argument("--seed", type=_seed, default=0, help="job seed (default 0)")
    p.add_argument("--nsam", type=_positive_int, default=abc.n_sam, help="draws per ε level")
    p.add_argument("--epsilon", type=_positive_float, default=abc.epsilon, help="initial ε₀")
    p.add_argument("--max-rounds", type=_positive_int, default=abc.max_rounds, help="ε levels")
    p.add_argument(
        "--accept",
        type=_positive_int,
        default=abc.accept,
        metavar="K",
        help="keep the K lowest accepted tickets of the deciding round (a posterior sample; "
        "default 1, the paper's Algorithm 2)",
    )
    p.add_argument(
        "--no-early-rejection",
        action="store_true",
        help="simulate every ticket to the end (same answer, slower; exact distances for all)",
    )
    p.add_argument("--ntrj", type=_positive_int, default=defaults.n_trj, help="episodes per θ")
    p.add_argument("--nrol", type=_positive_int, default=defaults.n_rol, help="planner rollouts")
    p.add_argument("--delta", type=_probability, default=defaults.delta, help="Hoeffding δ")
    p.add_argument(
        "--statistic", choices=STATISTICS, default=defaults.statistic, help="distance (SPEC §2)"
    )
    p.add_argument(
        "--geometric",
        action="store_true",
        help="geometric episode model: stop w.p. 1−γ per step, undiscounted sum",
    )
    p.add_argument(
        "--eval-episodes", type=_positive_int, default=defaults.eval_episodes, help="evaluation"
    )
    p.add_argument(
        "--lspi-select",
        type=_count,
        default=LspiSettings().select_episodes,
        metavar="EPISODES",
        help="when LSPI ends without converging, keep the best of its last policies "
        "(two unless --lspi-select-iterates says more), judged on this many episodes in the "
        "planning model (default %(default)s; 0 returns the last iterate, as in the paper)",
    )
    p.add_argument(
        "--lspi-select-iterates",
        type=_two_or_more,
        default=LspiSettings().select_iterates,
        metavar="K",
        help="how many of LSPI's final iterates --lspi-select judges (default %(default)s, a "
        "2-cycle's members; the iteration budget, 25, judges them all)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument(
        "--out",
        metavar="DIR",
        help="also write result.json, tickets, posterior and policy (npz) into DIR, "
        "for abcrl report DIR",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="abcrl", description="Likelihood-free Bayesian reinforcement learning (ABC-RL)."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser(
        "solve",
        help="ABC-LSPI and the LSPI baseline in one process (the sequential reference)",
        description="Draw N_dat random-policy episodes from the real environment, run ABC-LSPI "
        "and LSPI on them, evaluate both and the random policy. A job file (TOML, "
        "docs/job-files.md) may give the job; flags override its values.",
        allow_abbrev=False,
    )
    _add_experiment_options(p, ndat_required=False)
    p.set_defaults(error=p.error)

    p = sub.add_parser(
        "run",
        help="the same experiment on a cluster (a local one by default)",
        description="Run ABC-LSPI with sampler and planner workers over zenoh. Without "
        "--connect it starts a router, 2 samplers and 1 planner on loopback and stops them after. "
        "A job file (TOML, docs/job-files.md) may give the job; flags override its values.",
        allow_abbrev=False,
    )
    _add_experiment_options(p, ndat_required=False)
    from abcrl.services.coordinator.main import add_run_options

    add_run_options(p, workers, _timeout)
    p.set_defaults(error=p.error)

    p = sub.add_parser("experiment", help="the paper's experiments (Fig. 3 offline performance)")
    exp = p.add_subparsers(dest="experiment", required=True, metavar="EXPERIMENT")
    p = exp.add_parser(
        "offline",
        help="Fig. 3: ABC-LSPI and LSPI against N_dat, many runs, resumable",
        description="The paper's Fig. 3 protocol (SPEC §7). Each run is seeded from "
        "(--seed, N_dat, run); rows already in DIR/runs.csv are not redone.",
    )
    p.add_argument("--env", required=True, choices=envs.names())
    p.add_argument(
        "--ndat",
        type=_int_list,
        default=_int_list("1,2,5,10,20,50,100,200,500,1000"),
        help="comma-separated N_dat values (default: the paper's ten)",
    )
    p.add_argument("--runs", type=_positive_int, default=100, help="runs per N_dat (default 100)")
    p.add_argument("--seed", type=_seed, default=0, help="experiment seed")
    p.add_argument(
        "--statistic",
        type=_statistic_list,
        default=["hoeffding"],
        help="hoeffding, utility, or both as hoeffding,utility",
    )
    p.add_argument(
        "--workers",
        type=workers("worker processes"),
        default=os.cpu_count() or 1,
        help="worker processes (default: one per core)",
    )
    p.add_argument(
        "--out", required=True, metavar="DIR", help="runs.csv, summary.json, fig3-ENV.png"
    )
    p.add_argument("--nsam", type=_positive_int, default=AbcSettings().n_sam)
    p.add_argument("--epsilon", type=_positive_float, default=AbcSettings().epsilon)
    p.add_argument("--ntrj", type=_positive_int, default=SolveSettings().n_trj)
    p.add_argument("--nrol", type=_positive_int, default=SolveSettings().n_rol)
    p.add_argument("--eval-episodes", type=_positive_int, default=SolveSettings().eval_episodes)
    p.add_argument(
        "--lspi-select",
        type=_count,
        default=LspiSettings().select_episodes,
        metavar="EPISODES",
        help="see abcrl solve --help (default %(default)s; 0: the paper's last iterate)",
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--samplers",
        type=workers("samplers"),
        metavar="N",
        help="run ABC and planning on a local cluster of N samplers (and "
        "--planners planners) instead of in the worker processes",
    )
    where.add_argument(
        "--connect",
        metavar="ENDPOINT",
        help="run ABC and planning on the cluster behind this router",
    )
    p.add_argument(
        "--planners",
        type=workers("planners"),
        default=1,
        help="planners of the local cluster with --samplers (default 1)",
    )
    p.add_argument("--no-plot", action="store_true", help="skip fig3-ENV.png")

    p = exp.add_parser(
        "value-distribution",
        help="Fig. 2: the logged policy's value in accepted pendulum models",
    )
    p.add_argument("--env", choices=envs.names(), default="pendulum")
    p.add_argument("--ndat", type=_positive_int, default=1000)
    p.add_argument("--nsam", type=_positive_int, default=10_000)
    p.add_argument(
        "--epsilon",
        type=_float_list,
        default=[1.0, 0.1],
        help="comma-separated thresholds (default 1,0.1)",
    )
    # Fig. 2 is the paper's experiment: its statistics only.
    p.add_argument("--statistic", choices=("hoeffding", "utility"), default="utility")
    p.add_argument(
        "--true-episodes",
        type=_positive_int,
        default=10_000,
        help="episodes for each accepted model's value (default 10⁴)",
    )
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--out", required=True, metavar="DIR")

    p = sub.add_parser("data", help="logged histories: generate one, check one")
    data = p.add_subparsers(dest="data", required=True, metavar="ACTION")
    p = data.add_parser(
        "generate",
        help="random-policy episodes of the real environment, written as a history",
        description="N_dat episodes of the uniformly random policy at θ*, seeded as abcrl solve "
        "--seed S draws its data, written in the format the suffix names (.npz or .jsonl; "
        "docs/data-format.md).",
    )
    p.add_argument("--env", required=True, type=_simulator, metavar="SIMULATOR")
    p.add_argument("--ndat", type=_positive_int, required=True, help="episodes")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--out", required=True, metavar="FILE", help="FILE.npz or FILE.jsonl")
    p = data.add_parser(
        "check",
        help="validate a history and summarise it",
        description="Validate FILE against the simulator's state dimensions and actions; print "
        "its episodes, lengths and mean discounted utility. A malformed file exits 2.",
    )
    p.add_argument("file", metavar="FILE")
    p.add_argument("--env", required=True, type=_simulator, metavar="SIMULATOR")
    p.add_argument("--json", action="store_true", help="print one JSON object")

    p = sub.add_parser(
        "report",
        help="summarise a job written with --out DIR, and draw its pictures",
        description="Print a text summary of DIR and write PNGs into it: the posterior "
        "sample against the prior and θ*, ε and acceptances per round, the distance "
        "distribution, and the returned policy's greedy actions (needs matplotlib).",
    )
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--no-plots", action="store_true", help="the text summary only")
    p.add_argument(
        "--axes",
        metavar="X,Y",
        help="the two state variables of the policy map, by name (default: the first two; "
        "the others are held at the middle of their bounds)",
    )

    p = sub.add_parser("router", help="a zenoh router for the cluster")
    p.add_argument(
        "--listen",
        action="append",
        required=True,
        metavar="ENDPOINT",
        help="e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    p.add_argument("--config", metavar="FILE", help="zenoh JSON5 config to start from")
    sub.add_parser("sampler", help="a sampler worker (see abcrl-sampler --help)", add_help=False)
    sub.add_parser("planner", help="a planner worker (see abcrl-planner --help)", add_help=False)
    p = sub.add_parser(
        "envs",
        help="the simulators: parameters, θ* and default prior",
        description="Without --env: the built-in simulators and the installed entry points. "
        "With --env: that simulator (a module:Class is imported to describe it).",
    )
    p.add_argument("--env", type=_simulator, metavar="SIMULATOR", help="describe this one")
    return parser


def _given(argv: Sequence[str], option: str) -> bool:
    return any(a == option or a.startswith(option + "=") for a in argv)


#: How each flag overrides a job file's settings.
_OVERRIDES = {
    "--seed": lambda s, a: replace(s, seed=a.seed),
    "--ndat": lambda s, a: replace(s, n_dat=a.ndat),
    "--nsam": lambda s, a: replace(s, abc=replace(s.abc, n_sam=a.nsam)),
    "--epsilon": lambda s, a: replace(s, abc=replace(s.abc, epsilon=a.epsilon)),
    "--max-rounds": lambda s, a: replace(s, abc=replace(s.abc, max_rounds=a.max_rounds)),
    "--no-early-rejection": lambda s, a: replace(s, abc=replace(s.abc, early_rejection=False)),
    "--accept": lambda s, a: replace(s, abc=replace(s.abc, accept=a.accept)),
    "--ntrj": lambda s, a: replace(s, n_trj=a.ntrj),
    "--nrol": lambda s, a: replace(s, n_rol=a.nrol),
    "--delta": lambda s, a: replace(s, delta=a.delta),
    "--statistic": lambda s, a: replace(s, statistic=a.statistic),
    "--geometric": lambda s, a: replace(s, geometric=True),
    "--eval-episodes": lambda s, a: replace(s, eval_episodes=a.eval_episodes),
    "--lspi-select": lambda s, a: replace(s, lspi=replace(s.lspi, select_episodes=a.lspi_select)),
    "--lspi-select-iterates": lambda s, a: replace(
        s, lspi=replace(s.lspi, select_iterates=a.lspi_select_iterates)
    ),
}


def _leaves(d: dict, prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_leaves(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def resume_conflict(args: argparse.Namespace, settings: SolveSettings) -> str | None:
    """Why the job flags given with ``--resume`` cannot apply, or None if each equals the journal's.

    A resumed job runs with its journaled settings: a flag that would change
    one is refused rather than silently ignored (the cluster-side options,
    ``--out`` and the like are not job settings and may differ).
    """
    argv = getattr(args, "argv", [])
    old = _leaves(settings.to_dict())
    for option, apply in _OVERRIDES.items():
        if not _given(argv, option):
            continue
        new = _leaves(apply(settings, args).to_dict())
        changed = [f"{k} = {old[k]!r}" for k in old if new.get(k) != old[k]]
        if changed:
            dest = option.lstrip("-").replace("-", "_")
            value = getattr(args, dest)
            shown = option if isinstance(value, bool) else f"{option} {value}"
            return (
                f"{shown} differs from job {args.resume}'s journaled setting "
                f"({', '.join(changed)}); --resume runs the job as journaled: drop the flag"
            )
    return None


def job_from_args(args: argparse.Namespace):
    """(simulator, settings, prior, data file, simulator config) from flags, or a job file + flags.

    Raises ValueError (a JobFileError or a limit) with the problem in one line.
    """
    if not args.job:
        return args.env, settings_from_args(args), None, getattr(args, "data", None), None
    from abcrl.files.jobfile import load_job

    job = load_job(args.job)
    argv = args.argv
    settings = job.settings
    for option, apply in _OVERRIDES.items():
        if _given(argv, option):
            settings = apply(settings, args)
    env = args.env if _given(argv, "--env") else job.simulator
    data = job.data
    if _given(argv, "--data"):
        data = args.data
    elif _given(argv, "--ndat"):
        data = None
    return env, settings, job.prior, (str(data) if data else None), job.simulator_config


def resolve_job(args: argparse.Namespace):
    """(simulator, settings, prior, data, data file) ready to run; N_dat from the data file.

    Raises ValueError (a job-file field, a limit, a name, a data file) with one line.
    """
    from abcrl.files.datafile import load_history
    from abcrl.files.jobfile import check_prior

    env, settings, prior, data_file, config = job_from_args(args)
    argv = getattr(args, "argv", [])
    # A problem with what the job file named is said with the file and the field.
    env_in_file = bool(args.job) and not _given(argv, "--env")
    data_in_file = bool(args.job) and not (_given(argv, "--data") or _given(argv, "--ndat"))
    try:
        sim = envs.make(env, config=config)
    except ValueError as exc:
        if not env_in_file:
            raise
        raise ValueError(f"{args.job}: simulator = {env!r}: {exc}") from None
    prior = check_prior(prior, sim, str(args.job) if args.job else "the job")
    where = f"{args.job}: " if args.job else ""
    try:  # a prior that can draw a non-model, or tickets of unbounded work: before any work
        check_model_work(sim, prior or sim.default_prior(), settings.n_trj, settings.horizon)
    except ValueError as exc:
        raise ValueError(f"{where}{exc}") from None
    data = None
    if data_file:
        try:
            data = load_history(data_file, sim, gamma=settings.gamma)
        except ValueError as exc:
            if not data_in_file:
                raise
            raise ValueError(
                f"{args.job}: data: {exc} (the path is taken relative to the job file's folder)"
            ) from None
        settings = replace(settings, n_dat=int(data.utility.size))
    return sim, settings, prior, data, data_file


def settings_from_args(args: argparse.Namespace) -> SolveSettings:
    return SolveSettings(
        # With --data the file's episode count replaces this (resolve_job).
        n_dat=args.ndat if args.ndat is not None else 1,
        seed=args.seed,
        abc=AbcSettings(
            n_sam=args.nsam,
            epsilon=args.epsilon,
            max_rounds=args.max_rounds,
            early_rejection=not args.no_early_rejection,
            accept=args.accept,
        ),
        n_trj=args.ntrj,
        n_rol=args.nrol,
        delta=args.delta,
        statistic=args.statistic,
        eval_episodes=args.eval_episodes,
        geometric=args.geometric,
        lspi=LspiSettings(
            select_episodes=args.lspi_select, select_iterates=args.lspi_select_iterates
        ),
    )


def format_summary(result: dict, title: str = "abcrl solve") -> str:
    acc = result["accepted"]
    params = ", ".join(f"{k}={v:.4g}" for k, v in acc["params"].items())
    star = ", ".join(f"{v:.4g}" for v in result["theta_star"])
    v, s = result["values"], result["seconds"]
    return "\n".join(
        [
            f"{title}  env={result['env']}  seed={result['seed']}  N_dat={result['n_dat']}",
            f"  observed mean utility    {result['data_utility']:.3f}",
            f"  statistic                {result['statistic']} "
            f"(bound term {result['statistic_bound']:.3f})",
            f"  accepted ticket          {acc['ticket']} at ε={result['epsilon']:g} "
            f"after {result['rounds']} round(s), {result['tickets_simulated']} tickets simulated",
            f"  accepted θ               {params}",
            f"  θ*                       {star}",
            f"  distance                 {acc['distance']:.4f}",
            "  value in the real environment (mean discounted utility):",
            f"    ABC-LSPI               {v['abc_lspi']:9.3f}",
            f"    LSPI on the data       {v['lspi']:9.3f}",
            f"    random policy          {v['random']:9.3f}",
            f"  seconds: abc {s['abc']:.2f}, planning {s['planning']:.2f}, "
            f"lspi {s['lspi']:.2f}, evaluation {s['evaluation']:.2f}, total {s['total']:.2f}",
        ]
    )


def _cmd_solve(args: argparse.Namespace) -> int:
    try:
        sim, settings, prior, data, _ = resolve_job(args)
        on_abc, write_out = keep_for_out(args, sim, prior)
    except ValueError as exc:  # job-file fields, limits, names, data files, --out DIR
        print(f"abcrl solve: {exc}", file=sys.stderr)
        return 2
    try:
        result = solve(sim, settings, prior, data=data, on_abc=on_abc)
    except NoModelAccepted as exc:
        print(f"abcrl solve: {exc}", file=sys.stderr)
        return 1
    except InvalidTheta as exc:  # e.g. a prior whose draws overflow to inf
        print(f"abcrl solve: the prior drew an invalid model: {exc}", file=sys.stderr)
        return 2
    written = write_out(result)
    if note := posterior_shortfall(result):
        print(note, file=sys.stderr)
    if args.json:
        json.dump(result, sys.stdout)
        sys.stdout.write("\n")
    else:
        print(format_summary(result))
    return 0 if written else 1


def _cmd_envs(args: argparse.Namespace) -> int:
    if args.env is not None:
        try:
            print(_describe(envs.make(args.env)))
        except (ValueError, ImportError) as exc:
            print(f"abcrl envs: {exc}", file=sys.stderr)
            return 2
        return 0
    for name in envs.names():
        print(_describe(envs.make(name)))
    for name, path in sorted(envs.entry_points().items()):
        print(f"{name}: entry point {path} (abcrl envs --env {name} describes it)")
    return 0


def _describe(sim: envs.Simulator) -> str:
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


def main(argv: Sequence[str] | None = None) -> int:
    try:
        status = _main(argv)
        sys.stdout.flush()  # a closed pipe shows here, not in Python's own flush at exit
        return status
    except BrokenPipeError:
        # `abcrl report DIR | head`: the reader left. Say nothing more, as other
        # command-line tools do, and point stdout at /dev/null so that Python's
        # own flush at exit does not raise again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + 13  # killed by SIGPIPE, as a shell reports it


def _main(argv: Sequence[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # The workers parse their own options (they are also abcrl-sampler / abcrl-planner).
    if argv and argv[0] in ("sampler", "planner"):
        if argv[0] == "sampler":
            from abcrl.services.sampler.main import main as worker_main
        else:
            from abcrl.services.planner.main import main as worker_main
        return worker_main(argv[1:])
    args = build_parser().parse_args(argv)
    args.argv = argv
    if args.command == "solve":
        _check_job_source(args, "a job file")
        return _cmd_solve(args)
    if args.command == "run":
        if args.resume:
            if args.env or args.ndat or args.data or args.job:
                args.error(
                    "--resume JOB_ID takes the job's own settings: drop --env, --ndat, --data "
                    "and the job file"
                )
        else:
            _check_job_source(args, "a job file, or --resume")
        return _cmd_run(args)
    if args.command == "experiment":
        return _cmd_experiment(args)
    if args.command == "router":
        from abcrl.services.coordinator.main import router_command

        return router_command(args)
    if args.command == "data":
        return _cmd_data(args)
    if args.command == "report":
        return _cmd_report(args)
    return _cmd_envs(args)


def _check_job_source(args: argparse.Namespace, alternatives: str) -> None:
    """A job comes from a file, or from --env with exactly one of --ndat and --data."""
    if args.job:
        if args.ndat is not None and args.data is not None:
            args.error("give at most one of --ndat N and --data FILE")
    elif args.env is None:
        args.error(f"the following arguments are required: --env (or {alternatives})")
    elif (args.ndat is None) == (args.data is None):
        args.error("give exactly one of --ndat N (draw the data) and --data FILE")


def _cmd_report(args: argparse.Namespace) -> int:
    from abcrl.experiments.report import ReportError, plots, summary

    try:
        print(summary(args.dir))
        if not args.no_plots:
            axes = tuple(args.axes.split(",")) if args.axes else None
            for path in plots(args.dir, map_axes=axes):
                print(f"  wrote {path}")
    except ReportError as exc:
        print(f"abcrl report: {exc}", file=sys.stderr)
        return 2
    return 0


def keep_for_out(args: argparse.Namespace, sim, prior):
    """An ``on_abc`` hook for solve and the result writer for ``--out DIR`` (or Nones).

    A DIR the run may not replace is refused here, before any work (OutDirError,
    a ValueError). The writer returns False after saying in one line on stderr
    that the folder could not be written: the caller still prints the result.
    """
    if not getattr(args, "out", None):
        return None, lambda result: True
    from abcrl.files.outdir import OutDirError, check_out, write_out

    check_out(args.out)
    kept: dict = {}

    def on_abc(abc, planned) -> None:
        kept.update(abc=abc, planned=planned)

    def write(result: dict) -> bool:
        try:
            write_out(args.out, result, kept["abc"], kept["planned"], sim,
                      prior or sim.default_prior())  # fmt: skip
        except OutDirError as exc:
            print(f"abcrl {args.command}: {exc}; the result is on stdout only", file=sys.stderr)
            return False
        return True

    return on_abc, write


def _cmd_data(args: argparse.Namespace) -> int:
    from pathlib import Path

    from abcrl.files.datafile import DataFileError, load_history, save_history
    from abcrl.solve import observe

    sim = envs.make(args.env)
    gamma = SolveSettings().gamma
    if args.data == "generate":
        out = Path(args.out)
        if out.suffix not in (".npz", ".jsonl"):
            print(f"abcrl data generate: {out}: suffix must be .npz or .jsonl", file=sys.stderr)
            return 2
        from abcrl.limits import check_data_size

        horizon = SolveSettings().horizon
        try:
            check_data_size(n_dat=args.ndat, horizon=horizon)
        except ValueError as exc:
            print(f"abcrl data generate: {exc}", file=sys.stderr)
            return 2
        episodes = observe(sim, args.ndat, args.seed, horizon=horizon, gamma=gamma)
        save_history(out, episodes)
        print(f"{out}: {args.ndat} episodes of {sim.name}, Û_dat = {episodes.utility.mean():.4f}")
        return 0
    try:
        episodes = load_history(args.file, sim, gamma=gamma)
    except DataFileError as exc:
        print(f"abcrl data check: {exc}", file=sys.stderr)
        return 2
    length = episodes.length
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
    }
    if args.json:
        print(json.dumps(report))
    else:
        print(
            f"{args.file}: {report['episodes']} episodes of {sim.name} ({report['terminal']} ended "
            f"in the environment), {report['steps']} steps, lengths {length.min()}–"
            f"{length.max()} (median {np.median(length):g}), mean discounted utility "
            f"Û_dat = {report['mean_utility']:.4f} (γ = {gamma})"
        )
    return 0


def _cmd_experiment(args: argparse.Namespace) -> int:
    import time
    from pathlib import Path

    if args.experiment == "value-distribution":
        from abcrl.experiments.value_distribution import (
            fig2_settings,
            plot_fig2,
            value_distribution,
        )

        try:
            fig2_settings(
                n_dat=args.ndat, n_sam=args.nsam, epsilons=args.epsilon,
                statistic=args.statistic, true_episodes=args.true_episodes, seed=args.seed,
            )  # fmt: skip
        except ValueError as exc:  # limits: before any work
            print(f"abcrl experiment value-distribution: {exc}", file=sys.stderr)
            return 2
        out = Path(args.out)
        summary = value_distribution(
            env=args.env,
            n_dat=args.ndat,
            n_sam=args.nsam,
            epsilons=args.epsilon,
            statistic=args.statistic,
            true_episodes=args.true_episodes,
            seed=args.seed,
            out=out,
        )
        summary["true_episodes"] = args.true_episodes
        from abcrl.files import atomic

        atomic.write_text(out / "fig2-summary.json", json.dumps(summary, indent=1))
        plot_fig2(out, summary)
        print(json.dumps(summary, indent=1))
        return 0

    from abcrl.experiments.offline import check_experiment, run_offline, write_summary

    out = Path(args.out)
    options = {
        "abc": {"n_sam": args.nsam, "epsilon": args.epsilon},
        "n_trj": args.ntrj,
        "n_rol": args.nrol,
        "eval_episodes": args.eval_episodes,
        "lspi": {"select_episodes": args.lspi_select},
    }
    try:
        check_experiment(
            statistics=args.statistic, n_dats=args.ndat, runs=args.runs, seed=args.seed,
            options=options,
        )  # fmt: skip
    except ValueError as exc:  # limits: before any work
        print(f"abcrl experiment offline: {exc}", file=sys.stderr)
        return 2
    t0 = time.monotonic()
    tty = sys.stderr.isatty()

    first: list[int] = []  # runs already done when this invocation started (resume)

    def progress(done: int, total: int) -> None:
        if not first:
            first.append(done)
        if not tty and done not in (first[0], total):
            return
        frac = done / total if total else 1.0
        bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
        rate = (time.monotonic() - t0) / max(done - first[0], 1)
        eta = rate * (total - done) if done > first[0] else float("nan")
        sys.stderr.write(f"\r[{bar}] {done}/{total} runs  ETA {eta / 60:5.1f} min ")
        sys.stderr.flush()

    def go(connect: str | None) -> list[dict]:
        return run_offline(
            env=args.env,
            statistics=args.statistic,
            n_dats=args.ndat,
            runs=args.runs,
            seed=args.seed,
            out=out,
            workers=args.workers,
            options=options,
            progress=progress,
            connect=connect,
        )

    try:
        if args.samplers:
            from abcrl.services.coordinator.cluster import LocalCluster

            with LocalCluster(args.samplers, args.planners) as endpoint:
                rows = go(endpoint)
        else:
            rows = go(args.connect)
    except KeyboardInterrupt:
        print(
            f"\nabcrl experiment: interrupted; finished runs are kept in {out / 'runs.csv'}",
            file=sys.stderr,
        )
        return 130
    sys.stderr.write("\n")
    summary = write_summary(out, rows)
    if not args.no_plot:
        from abcrl.experiments.plots import fig3

        fig3(summary, args.env, out / f"fig3-{args.env}.png")
    for r in summary:
        paper = "" if r["paper"] is None else f"  (paper {r['paper']:.1f})"
        print(
            f"{r['env']:13s} {r['statistic']:10s} N_dat={r['n_dat']:<5d} {r['method']:9s} "
            f"{r['mean']:8.2f}  [{r['ci_low']:8.2f}, {r['ci_high']:8.2f}]  "
            f"runs {r['runs']}{paper}"
        )
    print(
        f"wrote {out / 'runs.csv'}, {out / 'summary.json'}"
        + ("" if args.no_plot else f", {out / f'fig3-{args.env}.png'}")
    )
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from abcrl.services.coordinator.main import run_command

    return run_command(args, resolve_job)


if __name__ == "__main__":
    sys.exit(main())
