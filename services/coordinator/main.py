"""``abcrl run`` and ``abcrl router``: the coordinator's command line.

``abcrl run`` takes the options of ``abcrl solve`` and runs the same
experiment on a cluster: by default a local one (a router, 2 samplers, 1
planner as child processes), or a running one with ``--connect``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass

from abcrl.services.common import setup_logging

from abcrl import envs
from abcrl.files.journal import Journal, JournaledJob, JournalError, check_resumable, default_path
from abcrl.net import keys
from abcrl.net.session import ConnectError, client_config, open_session, router_config
from abcrl.rejection import AbcSettings, NoModelAccepted
from abcrl.solve import posterior_shortfall


def add_run_options(p: argparse.ArgumentParser, workers, seconds) -> None:
    """``workers(flag)``: a parser of a capped process count; ``seconds``: of a timeout."""
    p.add_argument(
        "--samplers",
        type=workers("samplers"),
        default=2,
        help="local cluster: sampler processes (default 2, one per core)",
    )
    p.add_argument(
        "--planners",
        type=workers("planners"),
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
    p.add_argument(
        "--journal",
        metavar="FILE",
        help="SQLite journal of job specs and ticket results "
        "(default $ABCRL_JOURNAL or ~/.local/state/abcrl/journal.sqlite)",
    )
    p.add_argument("--no-journal", action="store_true", help="keep no journal (no --resume)")
    p.add_argument(
        "--resume",
        metavar="JOB_ID",
        help="finish an interrupted job from the journal (its own settings; no journaled "
        "ticket is simulated again)",
    )


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def run_command(args: argparse.Namespace, resolve_job) -> int:
    # SIGINT too: Python installs no handler when it starts with SIGINT ignored
    # (a background job of a shell script), and the run must stop on it anyway.
    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _interrupt)
    log = setup_logging("coordinator", "run", args.verbose)
    if not args.verbose:
        log.setLevel("WARNING")
    journal = None
    try:
        journal = None if args.no_journal else Journal(args.journal or default_path())
        return _run(args, log, journal, resolve_job)
    except (JournalError, UsageError) as exc:  # the job's lock, its journaled state
        print(f"abcrl run: {exc}", file=sys.stderr)
        return 2
    finally:
        if journal is not None:
            journal.close()  # releases the job's lock, whatever happened


def _run(args: argparse.Namespace, log, journal: Journal | None, resolve_job) -> int:
    from abcrl.services.coordinator.cluster import LocalCluster
    from abcrl.services.coordinator.job import JobRefused, JobTimeout

    job = _job_to_run(args, journal, resolve_job)
    if job.finished is not None:  # resuming a job that had already finished
        print(f"abcrl run: job {args.resume} had already finished", file=sys.stderr)
        print(json.dumps(job.finished) if args.json else json.dumps(job.finished, indent=1))
        return 0
    progress = _progress_printer() if (sys.stderr.isatty() and not args.json) else None
    extra: dict = {}
    from abcrl.cli import keep_for_out

    try:
        on_abc, write_out = keep_for_out(args, job.sim, job.prior)
    except ValueError as exc:  # an --out DIR the run may not replace
        raise UsageError(str(exc)) from None

    def run_on(endpoints: list[str]) -> dict:
        conf = client_config(endpoints, config_file=args.config, lease_ms=None)
        with open_session(conf, ", ".join(endpoints)) as session:
            result = solve_on_cluster(
                session,
                job.sim,
                job.settings,
                log,
                data=job.data,
                timeout=args.timeout,
                plan_timeout=args.plan_timeout,
                on_progress=progress,
                journal=journal,
                resume=job.resume,
                run_record=job.record,
                prior=job.prior,
                on_abc=on_abc,
            )
        extra.update(
            {k: result.pop(k) for k in ("job", "workers", "dropped", "refused", "journal")}
        )
        if journal is not None:
            journal.finish(extra["job"], {**result, **extra})
        return result

    t0 = time.perf_counter()
    try:
        if args.connect:
            result = run_on(args.connect)
        else:
            path = envs.resolve(envs.spec_of(job.sim))  # a user's simulator: its workers allow it
            allow = [path.split(":")[0]] if path else []
            if envs.config_of(job.sim) is not None:
                allow = ["gymnasium"]
            with LocalCluster(
                args.samplers, args.planners, verbose=args.verbose, allow=allow
            ) as endpoint:
                result = run_on([endpoint])
    except ConnectError as exc:
        print(f"abcrl run: {exc}", file=sys.stderr)
        return 1
    except (NoModelAccepted, JobTimeout, JobRefused) as exc:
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
    written = write_out(result)
    if note := posterior_shortfall(result):
        print(note, file=sys.stderr)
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
        for name, why in result["refused"].items():
            print(f"  refused by {name:13s} {why}")
    return 0 if written else 1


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
    journal: Journal | None = None,
    resume: JournaledJob | None = None,
    run_record: dict | None = None,
    prior=None,
    on_abc=None,
) -> dict:
    """:func:`abcrl.solve.solve` with ABC on the cluster's samplers and planning on its planners.

    The result has solve's fields plus ``job``, ``workers``, ``dropped``, ``refused`` and
    ``journal`` (its path, and the tickets resumed from it and simulated again).
    """
    from abcrl.services.coordinator.job import ClusterJob

    from abcrl.limits import check_timeout
    from abcrl.net.jobspec import job_to_wire
    from abcrl.net.messages import encode
    from abcrl.solve import solve

    check_timeout("timeout", timeout)
    check_timeout("plan_timeout", plan_timeout)

    jobs: list[ClusterJob] = []

    def sampler(job, abc: AbcSettings):
        if resume is not None:  # before any lease: is the journal what this job would compute?
            spec = encode("job_spec", job_to_wire(resume.id, job))
            check_resumable(resume, job, spec, abc.n_sam * abc.max_rounds)
            if _job_alive(session, resume.id):  # a coordinator with another copy of the journal
                raise UsageError(
                    f"job {resume.id} is being run by another coordinator on this cluster (its "
                    f"token {keys.alive('job', resume.id)} is up); wait for it to finish, or stop "
                    "it first"
                )
        cj = ClusterJob(
            session,
            job,
            abc,
            log,
            timeout=timeout,
            on_progress=on_progress,
            journal=journal,
            resume=resume,
            run_record=run_record or {},
        )
        jobs.append(cj)
        if journal is not None:  # not a warning: where to resume from, should it come to that
            print(
                f"abcrl run: job {cj.job_id} journaled in {journal.path} "
                f"(after a crash: abcrl run --resume {cj.job_id})",
                file=sys.stderr,
                flush=True,
            )
        return cj.sample()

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
        result = solve(
            sim, settings, prior, data=data, sampler=sampler, planner=planner, on_abc=on_abc
        )
    finally:
        for cj in jobs:
            cj.close()
    cj = jobs[-1]
    result.update(
        job=cj.job_id, workers=cj.workers(), dropped=dict(cj.drop.counts), refused=dict(cj.refused)
    )
    result["journal"] = {
        "path": None if journal is None else str(journal.path),
        "resumed_tickets": cj.ledger.preloaded,
        "resimulated_tickets": cj.ledger.released_preloaded,
    }
    return result


def _job_alive(session, job_id: str, timeout: float = 2.0) -> bool:
    """Whether some coordinator on the cluster holds the job's liveliness token now."""
    replies = session.liveliness().get(keys.alive("job", job_id), timeout=timeout)
    return any(reply.ok is not None for reply in replies)


class UsageError(ValueError):
    """A run that cannot start as asked (exit code 2)."""


@dataclass
class JobToRun:
    sim: object
    settings: object
    data: object
    record: dict  # what the journal keeps to start it again
    resume: JournaledJob | None = None
    finished: dict | None = None  # the result, when a resumed job had already finished
    prior: object = None  # None: the simulator's default


def _job_to_run(args: argparse.Namespace, journal: Journal | None, resolve_job) -> JobToRun:
    """The job from the command line (flags, or a job file and flags), or the journal (--resume)."""
    from abcrl.priors import prior_from_spec
    from abcrl.solve import SolveSettings

    if args.resume:
        if journal is None:
            raise UsageError("--resume needs the journal; drop --no-journal")
        jj = journal.load(args.resume)
        from abcrl.cli import resume_conflict

        try:
            settings = SolveSettings.from_dict(jj.run["settings"])
        except (KeyError, ValueError, TypeError, AttributeError) as exc:
            raise JournalError(
                f"job {args.resume}: its journaled settings are unusable: {exc!r}"
            ) from None
        if conflict := resume_conflict(args, settings):
            raise UsageError(conflict)
        if jj.finished:
            return JobToRun(None, None, None, jj.run, jj, finished=jj.result)
        try:
            sim = envs.make(jj.run["env"], config=jj.run.get("simulator_config"))
            prior = prior_from_spec(jj.run["prior"]) if jj.run.get("prior") else None
            data_file = jj.run.get("data")
            if data_file:
                data_file = {"path": str(data_file["path"]), "sha256": str(data_file["sha256"])}
        except (KeyError, ValueError, TypeError, AttributeError) as exc:
            raise JournalError(
                f"job {args.resume}: its journaled run is unusable: {exc!r}"
            ) from None
        journal.lock(args.resume)  # one coordinator per job; JobLocked says who has it
        data = None
        if data_file:
            data = _load_data(data_file["path"], sim)
            if _sha256(data_file["path"]) != data_file["sha256"]:
                raise UsageError(
                    f"job {args.resume}: the data file {data_file['path']!r} changed since the "
                    "job started; it cannot be resumed"
                )
        return JobToRun(sim, settings, data, jj.run, jj, prior=prior)
    try:
        sim, settings, prior, data, data_path = resolve_job(args)
    except ValueError as exc:  # job-file fields, limits, names, data files
        raise UsageError(str(exc)) from None
    data_file = None
    if data_path:
        data_file = {"path": os.path.abspath(data_path), "sha256": _sha256(data_path)}
    record = {
        "env": envs.spec_of(sim),
        "settings": settings.to_dict(),
        "data": data_file,
        "prior": None if prior is None else prior.to_spec(),
        "simulator_config": envs.config_of(sim),
    }
    return JobToRun(sim, settings, data, record, prior=prior)


def _load_data(path: str, sim):
    from abcrl.files.datafile import DataFileError, load_history

    try:
        return load_history(path, sim, gamma=0.99)
    except DataFileError as exc:
        raise UsageError(str(exc)) from None


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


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
