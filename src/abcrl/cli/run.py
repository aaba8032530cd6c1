"""``abcrl run``: the job of ``abcrl solve`` on a cluster, a local one by default.

Without ``--connect`` it starts a router, samplers and planners on loopback
(abcrl.services.coordinator.cluster) and stops them after; the job itself goes
through the coordinator's API (abcrl.services.coordinator.api).
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from abcrl import envs
from abcrl.cli import options
from abcrl.cli.jobs import UsageError, check_job_source, given, job_to_run
from abcrl.cli.output import keep_for_out, print_result, round_progress
from abcrl.files.journal import Journal, JournalError, default_path
from abcrl.files.outdir import OutDirError
from abcrl.net.session import (
    ConfigError,
    ConnectError,
    client_config,
    config_owner,
    open_session,
)
from abcrl.rejection import NoModelAccepted
from abcrl.services.common import setup_logging
from abcrl.services.coordinator.api import JobElsewhere, solve_on_cluster
from abcrl.services.coordinator.cluster import LocalCluster
from abcrl.services.coordinator.errors import JobRefused, JobTimeout, JobUnsendable
from abcrl.user_errors import SimulatorError

#: A local cluster's processes by default: one sampler per core of a 2-core laptop.
SAMPLERS, PLANNERS = 2, 1


def add(sub) -> None:
    p = sub.add_parser(
        "run",
        help="the same experiment on a cluster (a local one by default)",
        description="Run ABC-LSPI with sampler and planner workers over zenoh. Without "
        "--connect it starts a router, 2 samplers and 1 planner on loopback and stops them after. "
        "A job file (TOML, docs/job-files.md) may give the job; flags override its values.",
        allow_abbrev=False,
    )
    options.add_job(p)
    add_cluster(p, "job")
    p.set_defaults(func=run)


def add_cluster(p, what: str) -> None:
    """The options of a command that runs on a cluster: ``run``'s and ``online``'s."""
    p.add_argument(
        "--samplers",
        type=options.workers("samplers"),
        default=options.SUPPRESS,
        help=f"local cluster: sampler processes (default {SAMPLERS}, one per core)",
    )
    p.add_argument(
        "--planners",
        type=options.workers("planners"),
        default=options.SUPPRESS,
        help=f"local cluster: planner processes (default {PLANNERS})",
    )
    options.add_connect(p, why="use the running cluster behind this router endpoint instead")
    p.add_argument(
        "--timeout",
        type=options.seconds,
        default=60.0,
        help="give up after this many seconds with no sampler or planner alive, or no "
        "progress (default 60)",
    )
    p.add_argument(
        "--plan-timeout",
        type=options.seconds,
        default=600.0,
        help="seconds one planner may take before the next one is asked (default 600)",
    )
    p.add_argument(
        "--verbose", action="store_true", help="log the coordinator's and workers' steps"
    )
    p.add_argument(
        "--journal",
        type=options.file_path,
        metavar="FILE",
        help="SQLite journal of job specs and ticket results "
        "(default $ABCRL_JOURNAL or ~/.local/state/abcrl/journal.sqlite)",
    )
    p.add_argument("--no-journal", action="store_true", help="keep no journal (no --resume)")
    p.add_argument(
        "--resume",
        type=options.identifier,
        metavar=f"{what.upper()}_ID",
        help=f"finish an interrupted {what} from the journal (its own settings; no journaled "
        "ticket is simulated again)",
    )


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def run(args: argparse.Namespace) -> int:
    if args.connect and (given(args, "samplers") or given(args, "planners")):
        args.error("--samplers and --planners size a local cluster: not with --connect")
    if args.resume:
        if args.job or any(given(args, d) for d in ("env", "ndat", "data")):
            args.error(
                "--resume JOB_ID takes the job's own settings: drop --env, --ndat, --data "
                "and the job file"
            )
    else:
        check_job_source(args, "a job file, or --resume")
    return as_coordinator(args, "run", _run)


def as_coordinator(args: argparse.Namespace, command: str, body) -> int:
    """A command that coordinates jobs (run, online): its signals, its log and its journal
    around ``body(args, log, journal)``; a journal, lock, config or usage problem exits 2."""
    # SIGINT too: Python installs no handler when it starts with SIGINT ignored
    # (a background job of a shell script), and the run must stop on it anyway.
    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _interrupt)
    log = setup_logging("coordinator", command, args.verbose)
    if not args.verbose:
        log.setLevel("WARNING")
    journal = None
    try:
        path = Path(args.journal or default_path())
        if path.is_dir() and not args.no_journal:
            raise UsageError(f"journal {path}: is a directory, not a journal file (see --journal)")
        if args.resume and not args.no_journal and not path.is_file():
            raise UsageError(f"--resume {args.resume}: no journal at {path} (see --journal)")
        journal = None if args.no_journal else Journal(path)
        return body(args, log, journal)
    except (JournalError, UsageError, JobElsewhere, ConfigError, OutDirError) as exc:
        print(f"abcrl {command}: {exc}", file=sys.stderr)
        return 2
    finally:
        if journal is not None:
            journal.close()  # releases the jobs' locks, whatever happened


def _run(args: argparse.Namespace, log, journal: Journal | None) -> int:
    conf = client_config(args.connect or [], config_file=args.config)  # ConfigError now
    owner = config_owner(conf)  # the job id goes under it (the TLS ACL's rule)
    job = job_to_run(args, journal)
    if job.finished is not None:  # resuming a job that had already finished
        print(f"abcrl run: job {args.resume} had already finished", file=sys.stderr)
        print_result(job.finished, args, "abcrl run")
        return 0
    progress = round_progress if (sys.stderr.isatty() and not args.json) else None
    try:
        on_abc, write_out = keep_for_out(args, job.sim, job.prior)
    except ValueError as exc:  # an --out DIR the run may not replace
        raise UsageError(str(exc)) from None

    started: list[str] = []

    def announce(job_id: str) -> None:  # not a warning: where to resume from, if need be
        started.append(job_id)
        if job.resume is not None and job_id == job.resume.id:
            print(f"abcrl run: job {job_id} resumed: {len(job.resume.results)} journaled "
                  "tickets loaded", file=sys.stderr, flush=True)  # fmt: skip
        if journal is not None:
            print(
                f"abcrl run: job {job_id} journaled in {journal.path} "
                f"(after a crash: {options.resume_command('run', job_id, args)})",
                file=sys.stderr,
                flush=True,
            )

    extra: dict = {}

    samplers = getattr(args, "samplers", SAMPLERS)
    planners = getattr(args, "planners", PLANNERS)
    t0 = time.perf_counter()
    try:
        with cluster_session(args, job.sim, job.data) as session:
            result = solve_on_cluster(
                session, job.sim, job.settings, log, data=job.data, timeout=args.timeout,
                plan_timeout=args.plan_timeout, on_progress=progress, on_start=announce,
                journal=journal, resume=job.resume, run_record=job.record, prior=job.prior,
                on_abc=on_abc, owner=owner,
            )  # fmt: skip
        extra.update(
            {k: result.pop(k) for k in ("job", "workers", "dropped", "refused", "journal")}
        )
        if journal is not None:
            journal.finish(extra["job"], {**result, **extra})
    except (ConnectError, NoModelAccepted, JobTimeout, JobRefused) as exc:
        print(f"abcrl run: {exc}", file=sys.stderr)
        return 2 if isinstance(exc, JobRefused) and exc.job_fault else 1  # 2: as solve says
    except (SimulatorError, JobUnsendable) as exc:  # e.g. in the features pilot: as solve
        print(f"abcrl run: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if progress is not None:
            sys.stderr.write("\n")  # off the progress line
        where = "the cluster's workers go on" if args.connect else "the local workers stopped"
        again = (
            f"; {options.resume_command('run', started[0], args)} finishes it"
            if started and journal
            else ""
        )
        print(f"abcrl run: interrupted; {where}{again}", file=sys.stderr)
        return 130
    if progress is not None:
        sys.stderr.write("\n")
    result.update(extra)
    result["seconds"]["wall"] = time.perf_counter() - t0
    result["cluster"] = {
        "connect": args.connect or None,
        "samplers": None if args.connect else samplers,
        "planners": None if args.connect else planners,
    }
    written = write_out(result)
    print_result(result, args, "abcrl run")
    if not args.json:
        workers = ", ".join(f"{n}: {w['tickets']}" for n, w in result["workers"].items())
        print(f"  tickets per sampler      {workers}")
        if result["dropped"]:
            print(f"  messages dropped         {result['dropped']}")
        for name, why in result["refused"].items():
            print(f"  refused by {name:13s} {why}")
    return 0 if written else 1


@contextlib.contextmanager
def cluster_session(args: argparse.Namespace, sim, data) -> Iterator:
    """A session on the cluster the flags name: --connect's routers, or a local cluster
    (--samplers, --planners; its workers allow what the job needs) while it is open."""
    with contextlib.ExitStack() as stack:
        if args.connect:
            endpoints = list(args.connect)
        else:
            local = LocalCluster(
                getattr(args, "samplers", SAMPLERS), getattr(args, "planners", PLANNERS),
                verbose=args.verbose, allow=envs.modules_needed(sim, data),
            )  # fmt: skip
            endpoints = [stack.enter_context(local)]
        conf = client_config(endpoints, config_file=args.config, lease_ms=None)
        yield stack.enter_context(open_session(conf, ", ".join(endpoints)))

