"""``abcrl run`` and ``abcrl router``: the coordinator's command line.

``abcrl run`` takes the options of ``abcrl solve`` and runs the same
experiment on a cluster: by default a local one (a router, 2 samplers, 1
planner as child processes), or a running one with ``--connect``.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

from abcrl.services.common import setup_logging

from abcrl import envs
from abcrl.abc import AbcSettings, NoModelAccepted
from abcrl.net.session import ConnectError, client_config, open_session, router_config


def add_run_options(p: argparse.ArgumentParser, positive_int, seconds) -> None:
    p.add_argument(
        "--samplers",
        type=positive_int,
        default=2,
        help="local cluster: sampler processes (default 2, one per core)",
    )
    p.add_argument(
        "--planners",
        type=positive_int,
        default=1,
        help="local cluster: planner processes (default 1)",
    )
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="use the running cluster behind this router endpoint instead",
    )
    p.add_argument("--config", metavar="FILE", help="zenoh JSON5 config for --connect")
    p.add_argument(
        "--data",
        metavar="FILE",
        help="logged history (.npz or .jsonl, see docs/data-format.md) instead of --ndat",
    )
    p.add_argument(
        "--timeout",
        type=seconds,
        default=60.0,
        help="give up after this many seconds with no sampler or planner alive",
    )
    p.add_argument(
        "--plan-timeout",
        type=seconds,
        default=600.0,
        help="seconds one planner may take before the next one is asked",
    )
    p.add_argument(
        "--verbose", action="store_true", help="log the coordinator's and workers' steps"
    )


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def run_command(args: argparse.Namespace, settings_from_args) -> int:
    from abcrl.services.coordinator.cluster import LocalCluster
    from abcrl.services.coordinator.job import JobTimeout

    signal.signal(signal.SIGTERM, _interrupt)
    log = setup_logging("coordinator", "run", args.verbose)
    if not args.verbose:
        log.setLevel("WARNING")
    sim = envs.make(args.env)
    data = None
    if args.data:
        from abcrl.datafile import DataFileError, load_history

        try:
            data = load_history(args.data, sim, gamma=0.99)
        except DataFileError as exc:
            print(f"abcrl run: {exc}", file=sys.stderr)
            return 2
        args.ndat = int(data.utility.size)
    settings = settings_from_args(args)
    progress = _progress_printer() if (sys.stderr.isatty() and not args.json) else None
    extra: dict = {}

    def run_on(endpoints: list[str]) -> dict:
        conf = client_config(endpoints, config_file=args.config, lease_ms=None)
        with open_session(conf, ", ".join(endpoints)) as session:
            result = solve_on_cluster(
                session,
                sim,
                settings,
                log,
                data=data,
                timeout=args.timeout,
                plan_timeout=args.plan_timeout,
                on_progress=progress,
            )
        extra.update({k: result.pop(k) for k in ("job", "workers", "dropped")})
        return result

    t0 = time.perf_counter()
    try:
        if args.connect:
            result = run_on(args.connect)
        else:
            with LocalCluster(args.samplers, args.planners, verbose=args.verbose) as endpoint:
                result = run_on([endpoint])
    except ConnectError as exc:
        print(f"abcrl run: {exc}", file=sys.stderr)
        return 1
    except (NoModelAccepted, JobTimeout) as exc:
        print(f"abcrl run: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("abcrl run: interrupted; workers stopped", file=sys.stderr)
        return 130
    if progress is not None:
        sys.stderr.write("\n")
    result.update(extra)
    result["seconds"]["wall"] = time.perf_counter() - t0
    result["cluster"] = {
        "connect": args.connect or None,
        "samplers": None if args.connect else args.samplers,
        "planners": None if args.connect else args.planners,
    }
    if args.json:
        json.dump(result, sys.stdout)
        sys.stdout.write("\n")
    else:
        from abcrl.cli import format_summary

        print(format_summary(result, "abcrl run"))
        workers = ", ".join(f"{n}: {w['tickets']}" for n, w in result["workers"].items())
        print(f"  tickets per sampler      {workers}")
        if result["dropped"]:
            print(f"  messages dropped         {result['dropped']}")
    return 0


def solve_on_cluster(
    session,
    sim,
    settings,
    log,
    *,
    data=None,
    timeout: float = 60.0,
    plan_timeout: float = 600.0,
    on_progress=None,
) -> dict:
    """:func:`abcrl.solve.solve` with ABC on the cluster's samplers and planning on its planners.

    The result has solve's fields plus ``job``, ``workers`` and ``dropped``.
    """
    from abcrl.services.coordinator.job import ClusterJob

    from abcrl.solve import solve

    jobs: list[ClusterJob] = []

    def sampler(job, abc: AbcSettings):
        jobs.append(ClusterJob(session, job, abc, log, timeout=timeout, on_progress=on_progress))
        return jobs[-1].sample()

    def planner(sim_, theta, st):
        cj = jobs[-1]
        res = cj.plan(
            theta,
            n_rol=st.n_rol,
            horizon=st.horizon,
            seed=st.seed,
            settings=st.lspi,
            plan_timeout=plan_timeout,
        )
        cj.publish_policy(cj.ledger.decision.ticket, res.policy)
        return res

    try:
        result = solve(sim, settings, data=data, sampler=sampler, planner=planner)
    finally:
        for cj in jobs:
            cj.close()
    cj = jobs[-1]
    result.update(job=cj.job_id, workers=cj.workers(), dropped=dict(cj.drop.counts))
    return result


def _progress_printer():
    def show(p) -> None:
        sys.stderr.write(
            f"\r  round {p.round}  ε={p.epsilon:<10.4g} tickets {p.tickets:>7d} "
            f"({p.rate:7.0f}/s)  scanned {p.scan:>7d}  accepted so far {p.accepted}  "
            f"samplers alive {p.samplers}   "
        )
        sys.stderr.flush()

    return show


def router_command(args: argparse.Namespace) -> int:
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    log = setup_logging("router", "router", False)
    try:
        conf = router_config(args.listen, config_file=args.config)
        with open_session(conf, f"listen on {', '.join(args.listen)}"):
            log.info("router listening on %s", ", ".join(args.listen))
            while not stop.wait(0.5):
                pass
    except ConnectError as exc:
        print(f"abcrl router: {exc}", file=sys.stderr)
        return 1
    return 0
