"""``abcrl experiment offline|value-distribution``: the paper's Fig. 3 and Fig. 2."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

from abcrl import envs
from abcrl.auto_stride import AUTO
from abcrl.cli.options import (
    add_connect,
    comma_list,
    count,
    epsilon,
    feature_stride,
    integer,
    number,
    positive_int,
    seed,
    statistic_list,
    workers,
)
from abcrl.experiments.offline import OtherSetup, check_experiment, run_offline, write_summary
from abcrl.experiments.plots import fig3
from abcrl.experiments.value_distribution import fig2_settings, plot_fig2, value_distribution
from abcrl.files import atomic
from abcrl.fqi import FqiSettings
from abcrl.limits import MAX_PLAN_MODELS
from abcrl.lspi import LspiSettings
from abcrl.net.session import client_config
from abcrl.planning import PLANNERS
from abcrl.rejection import AbcSettings
from abcrl.sequential import SolveSettings
from abcrl.services.coordinator.api import ClusterSolver
from abcrl.services.coordinator.cluster import LocalCluster
from abcrl.smc import SmcSettings
from abcrl.value_iteration import GridSettings

PAPER_NDATS = "1,2,5,10,20,50,100,200,500,1000"


def add(sub) -> None:
    p = sub.add_parser("experiment", help="the paper's experiments (Fig. 3 and Fig. 2)")
    exp = p.add_subparsers(dest="experiment", required=True, metavar="EXPERIMENT")
    _add_offline(exp)
    _add_value_distribution(exp)


def _add_offline(exp) -> None:
    d, abc = SolveSettings(), AbcSettings()
    p = exp.add_parser(
        "offline",
        help="Fig. 3: ABC-LSPI and LSPI against N_dat, many runs, resumable",
        allow_abbrev=False,  # --sampler is not --samplers
        description="The paper's Fig. 3 protocol (docs/algorithm.md). Each run is seeded from "
        "(--seed, N_dat, run); rows already in DIR/runs.csv are not redone.",
    )
    p.add_argument("--env", required=True, choices=envs.names())
    p.add_argument(
        "--ndat",
        type=comma_list(positive_int),
        default=comma_list(positive_int)(PAPER_NDATS),
        help="comma-separated N_dat values (default: the paper's ten)",
    )
    p.add_argument("--runs", type=positive_int, default=100, help="runs per N_dat (default 100)")
    p.add_argument("--seed", type=seed, default=0, help="experiment seed (default 0)")
    p.add_argument(
        "--statistic",
        type=statistic_list,
        default=["hoeffding"],
        help="hoeffding, utility, features, ends, or several: utility,ends (default hoeffding)",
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
    p.add_argument(
        "--nsam", type=positive_int, default=abc.n_sam, help="as solve's (default %(default)s)"
    )
    p.add_argument(
        "--epsilon", type=epsilon, default=abc.epsilon, help="as solve's (default %(default)s)"
    )
    p.add_argument(
        "--ntrj", type=positive_int, default=d.n_trj, help="as solve's (default %(default)s)"
    )
    p.add_argument(
        "--nrol", type=positive_int, default=d.n_rol, help="as solve's (default %(default)s)"
    )
    p.add_argument(
        "--feature-stride", type=feature_stride, default=AUTO, metavar="M",
        help="as solve's, for the features and ends runs (default auto)",
    )  # fmt: skip
    p.add_argument(
        "--eval-episodes", type=positive_int, default=d.eval_episodes,
        help="as solve's (default %(default)s)",
    )  # fmt: skip
    p.add_argument(
        "--lspi-select",
        type=count,
        default=LspiSettings().select_episodes,
        metavar="EPISODES",
        help="see abcrl solve --help (default %(default)s; 0: the paper's last iterate)",
    )
    p.add_argument(
        "--planner", choices=PLANNERS, default="lspi", help="as solve's (default %(default)s)"
    )
    p.add_argument(
        "--grid-cells", type=integer(2), metavar="N", help="as solve's (with --planner "
        "value-iteration)",
    )  # fmt: skip
    p.add_argument(
        "--grid-samples", type=positive_int, metavar="N", help="as solve's (with --planner "
        "value-iteration)",
    )  # fmt: skip
    p.add_argument(
        "--fqi-trees", type=positive_int, metavar="N", help="as solve's (with --planner fqi)"
    )
    p.add_argument(
        "--fqi-samples", type=positive_int, metavar="N", help="as solve's (with --planner fqi)"
    )
    p.add_argument(
        "--plan-models", type=integer(1, MAX_PLAN_MODELS), default=1, metavar="K",
        help="as solve's (default %(default)s)",
    )  # fmt: skip
    p.add_argument(
        "--accept", type=positive_int, metavar="K", help="as solve's (default: --plan-models)"
    )
    p.add_argument(
        "--sampler", choices=("rejection", "smc"), default="rejection",
        help="as solve's (default %(default)s)",
    )  # fmt: skip
    p.add_argument(
        "--smc-population", type=integer(2), metavar="N", help="as solve's (with --sampler smc)"
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--samplers",
        type=workers("samplers"),
        metavar="N",
        help="run ABC and planning on a local cluster of N samplers (and "
        "--planners planners) instead of in the worker processes",
    )
    why = "run ABC and planning on the cluster behind this router"
    add_connect(where, many=False, config=False, why=why)
    p.add_argument(
        "--planners",
        type=workers("planners"),
        default=1,
        help="planners of the local cluster with --samplers (default 1)",
    )
    p.add_argument("--no-plot", action="store_true", help="skip fig3-ENV.png")
    p.set_defaults(func=offline)


def _add_value_distribution(exp) -> None:
    p = exp.add_parser(
        "value-distribution",
        help="Fig. 2: the logged policy's value in accepted pendulum models",
        description="The paper's Fig. 2: the distribution of the logged (random) policy's value "
        "in the models ABC accepts at each ε, against its value in the real environment.",
    )
    p.add_argument("--env", choices=envs.names(), default="pendulum", help="(default pendulum)")
    p.add_argument("--ndat", type=positive_int, default=1000, help="(default 1000)")
    p.add_argument("--nsam", type=positive_int, default=10_000, help="(default 10000)")
    p.add_argument(
        "--epsilon",
        type=comma_list(number(low=0, low_open=True)),
        default=[1.0, 0.1],
        help="comma-separated thresholds (default 1,0.1)",
    )
    # Fig. 2 is the paper's experiment: its statistics only.
    p.add_argument("--statistic", choices=("hoeffding", "utility"), default="utility")
    p.add_argument(
        "--true-episodes",
        type=positive_int,
        default=10_000,
        help="episodes for each accepted model's value (default 10⁴)",
    )
    p.add_argument("--seed", type=seed, default=0, help="(default 0)")
    p.add_argument("--out", required=True, metavar="DIR")
    p.set_defaults(func=fig2)


def fig2(args: argparse.Namespace) -> int:
    try:
        fig2_settings(
            n_dat=args.ndat, n_sam=args.nsam, epsilons=args.epsilon, statistic=args.statistic,
            true_episodes=args.true_episodes, seed=args.seed,
        )  # fmt: skip
    except ValueError as exc:  # limits: before any work
        print(f"abcrl experiment value-distribution: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    try:
        summary = value_distribution(
            env=args.env, n_dat=args.ndat, n_sam=args.nsam, epsilons=args.epsilon,
            statistic=args.statistic, true_episodes=args.true_episodes, seed=args.seed, out=out,
        )  # fmt: skip
        summary["true_episodes"] = args.true_episodes
        atomic.write_text(out / "fig2-summary.json", json.dumps(summary, indent=1))
        plot_fig2(out, summary)
    except OSError as exc:
        print(f"abcrl experiment value-distribution: cannot write {out}: {exc.strerror or exc}",
              file=sys.stderr)  # fmt: skip
        return 1
    print(json.dumps(summary, indent=1))
    return 0


def offline(args: argparse.Namespace) -> int:
    out = Path(args.out)
    options = {
        "abc": {"n_sam": args.nsam, "epsilon": args.epsilon},
        "n_trj": args.ntrj,
        "n_rol": args.nrol,
        "eval_episodes": args.eval_episodes,
        "lspi": {"select_episodes": args.lspi_select},
    }
    # Only what differs from the defaults, by value: a folder of earlier runs keeps its options.
    accept = args.accept or (args.plan_models if args.sampler == "rejection" else 1)
    if accept > 1:
        options["abc"]["accept"] = accept
    if args.plan_models > 1:
        options["plan_models"] = args.plan_models
    if args.feature_stride != AUTO:
        options["feature_stride"] = args.feature_stride
    if args.planner != "lspi":
        options["planner"] = args.planner
    if args.sampler != "rejection":
        options["sampler"] = args.sampler
    if args.smc_population is not None and args.smc_population != SmcSettings().population:
        options["smc"] = {"population": args.smc_population}
    grid = {"cells": args.grid_cells, "samples": args.grid_samples}
    default = GridSettings()
    grid = {k: v for k, v in grid.items() if v is not None and v != getattr(default, k)}
    if grid:
        options["grid"] = grid
    fqi = {"trees": args.fqi_trees, "samples": args.fqi_samples}
    fqi = {k: v for k, v in fqi.items() if v is not None and v != getattr(FqiSettings(), k)}
    if fqi:
        options["fqi"] = fqi
    try:
        check_experiment(
            env=args.env, statistics=args.statistic, n_dats=args.ndat, runs=args.runs,
            seed=args.seed, options=options,
        )  # fmt: skip
        if args.connect:
            client_config([args.connect])  # a bad endpoint: ConfigError, before any work
    except ValueError as exc:  # limits, the endpoint: before any work
        print(f"abcrl experiment offline: {exc}", file=sys.stderr)
        return 2

    # SIGINT too: Python installs no handler when it starts with SIGINT ignored (a
    # background job of a shell script), and the experiment must stop on it anyway.
    signal.signal(signal.SIGINT, signal.default_int_handler)

    def go(solver) -> list[dict]:
        return run_offline(
            env=args.env, statistics=args.statistic, n_dats=args.ndat, runs=args.runs,
            seed=args.seed, out=out, workers=args.workers, options=options,
            progress=_progress_bar(), solver=solver,
        )  # fmt: skip

    try:
        if args.samplers:
            with LocalCluster(args.samplers, args.planners) as endpoint:
                rows = go(ClusterSolver(endpoint))
        else:
            rows = go(ClusterSolver(args.connect) if args.connect else None)
    except OtherSetup as exc:
        print(f"abcrl experiment offline: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(
            f"abcrl experiment offline: cannot write {out}: {exc.strerror or exc}", file=sys.stderr
        )
        return 1
    except KeyboardInterrupt:
        print(
            f"\nabcrl experiment: interrupted; finished runs are kept in {out / 'runs.csv'}",
            file=sys.stderr,
        )
        return 130
    sys.stderr.write("\n")
    summary = write_summary(out, rows)
    if not args.no_plot:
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


def _progress_bar():
    """A progress(done, total) that draws a bar with an ETA (on a terminal, every update)."""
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
        eta = f"{rate * (total - done) / 60:5.1f}" if done > first[0] else "   --"
        sys.stderr.write(f"\r[{bar}] {done}/{total} runs  ETA {eta} min ")
        sys.stderr.flush()

    return progress
