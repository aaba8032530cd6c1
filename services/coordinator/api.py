"""The coordinator as a Python API: run one job on a cluster, get solve()'s result.

No argument parsing and no printing: :func:`solve_on_cluster` takes an open
zenoh session and returns the result dict (or raises); :func:`submit` does the
same on a thread and hands back a Future. ``abcrl run`` (abcrl.cli.run) and
the experiments' cluster backend (:class:`ClusterSolver`) are two callers.
"""

from __future__ import annotations

import atexit
import logging
import re
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor

from abcrl.code_id import code_id
from abcrl.files.journal import Journal, JournaledJob, JournalError
from abcrl.files.resume import check_resumable
from abcrl.limits import check_timeout
from abcrl.net import keys
from abcrl.net.codec import ProtocolError
from abcrl.net.messages import decode
from abcrl.net.session import client_config, open_session
from abcrl.rejection import AbcSettings
from abcrl.sequential import plan_arguments, solve
from abcrl.services.coordinator.job import ClusterJob, new_job_id, wire_spec


class JobElsewhere(RuntimeError):
    """The job being resumed is being run by another coordinator on this cluster."""


def solve_on_cluster(
    session,
    sim,
    settings,
    log: logging.Logger,
    *,
    data=None,
    timeout: float = 60.0,
    plan_timeout: float = 600.0,
    on_progress=None,
    on_start: Callable[[str], None] | None = None,
    journal: Journal | None = None,
    resume: JournaledJob | None = None,
    run_record: dict | None = None,
    prior=None,
    on_abc=None,
    job_id: str | None = None,
    owner: str | None = None,
) -> dict:
    """:func:`abcrl.sequential.solve` with ABC on the cluster's samplers, planning on its planners.

    ``on_start(job_id)`` is called once the job is announced; ``job_id`` names a new job
    (default: a fresh random id, under ``owner``'s name if given: abcrl.net.keys.owned).
    The result has
    solve's fields plus ``job``, ``workers``, ``dropped``, ``refused`` and
    ``journal`` (its path, and the tickets resumed from it and simulated again).
    """
    check_timeout("timeout", timeout)
    check_timeout("plan_timeout", plan_timeout)
    jobs: list[ClusterJob] = []
    # ABC-SMC: generation 0 is the job (its id, its record: what --resume names);
    # generation g ≥ 1 is journaled as the job ID-gG, resumed along with it.
    smc = settings.sampler == "smc"
    base = resume.id if resume is not None else (job_id or new_job_id(owner))
    known = {j["id"] for j in journal.jobs()} if smc and journal is not None else set()

    def generation(g: int) -> tuple[str, JournaledJob | None, dict]:
        """Generation g's job id, what the journal holds of it, and its record."""
        if g == 0:
            return base, resume, run_record or {}
        gen_id = smc_generation_id(base, g)
        record = {**(run_record or {}), "smc_run": base, "smc_generation": g}
        if gen_id not in known:
            return gen_id, None, record
        held = journal.load(gen_id)
        if not held.finished:
            journal.lock(gen_id)  # one coordinator per job; JobLocked says who has it
        return gen_id, held, record

    def sampler(job, abc: AbcSettings):
        g = len(jobs) if smc else 0
        this_id, this_resume, record = generation(g)
        if this_resume is not None:  # before any lease: is the journal what this job computes?
            check_same_code(this_resume, unreadable_ok=True)
            spec = wire_spec(this_resume.id, job)
            check_resumable(this_resume, job, spec, abc.n_sam * abc.max_rounds, abc.accept)
            if job_alive(session, this_resume.id):  # a coordinator with another copy of it
                raise JobElsewhere(
                    f"job {this_resume.id} is being run by another coordinator on this cluster "
                    f"(its token {keys.alive('job', this_resume.id)} is up); wait for it to "
                    "finish, or stop it first"
                )
        cj = ClusterJob(
            session, job, abc, log, timeout=timeout, on_progress=on_progress, journal=journal,
            resume=this_resume, run_record=record, job_id=this_id,
        )  # fmt: skip
        jobs.append(cj)
        if on_start is not None and g == 0:
            on_start(cj.job_id)
        res = cj.sample()
        if g > 0 and journal is not None and not (this_resume and this_resume.finished):
            journal.finish(this_id, {"accepted": {"ticket": res.ticket}, "epsilon": res.epsilon,
                                     "smc_run": base, "smc_generation": g})  # fmt: skip
        return res

    def planner(sim_, theta, st):
        return jobs[-1].plan(theta, plan_timeout=plan_timeout, **plan_arguments(st))

    def on_policy(ticket, policy):
        jobs[-1].publish_policy(ticket, policy)

    try:
        result = solve(
            sim, settings, prior, data=data, sampler=sampler, planner=planner, on_abc=on_abc,
            on_policy=on_policy,
        )  # fmt: skip
    finally:
        for cj in jobs:
            cj.close()
    cj = jobs[-1]
    result.update(
        job=jobs[0].job_id, workers=cj.workers(), dropped=dict(cj.drop.counts),
        refused=dict(cj.refused),
    )  # fmt: skip
    result["journal"] = {  # over every generation of an ABC-SMC run
        "path": None if journal is None else str(journal.path),
        "resumed_tickets": sum(j.ledger.preloaded for j in jobs),
        "resimulated_tickets": sum(j.ledger.released_preloaded for j in jobs),
    }
    return result


def check_same_code(jj: JournaledJob, *, unreadable_ok: bool = False) -> None:
    """Refuse (JournalError, one line) a journaled job written by other abcrl code: its
    tickets and result are that code's numbers (abcrl.code_id). A spec that does not
    decode (damage, or a journal from before code ids) is refused too, unless
    ``unreadable_ok`` (the caller compares the whole spec next and says so)."""
    theirs = journaled_code(jj.spec)
    if theirs is None:
        if unreadable_ok:
            return
        raise JournalError(
            f"job {jj.id}: its journaled job spec cannot be read (damaged, or written before "
            "code ids); it cannot be resumed"
        ) from None
    if theirs != code_id():
        raise JournalError(
            f"job {jj.id}: journaled by abcrl code {theirs}, this is {code_id()}: its numbers "
            "would mix with this code's; it cannot be resumed"
        )


def journaled_code(spec: bytes) -> str | None:
    """The abcrl code id a journaled job spec was written by; None if it does not decode."""
    try:
        return decode(spec, "job_spec")[1]["code"]
    except ProtocolError:
        return None


def smc_generation_id(run_id: str, g: int) -> str:
    """The journal's id for generation g ≥ 1 of the ABC-SMC run ``run_id``."""
    return f"{run_id}-g{g}"


def smc_run_of(job_id: str) -> str:
    """The inverse: the run a journaled job belongs to (itself, unless a generation)."""
    return re.sub(r"-g\d+$", "", job_id)


def submit(session, sim, settings, log: logging.Logger, **options) -> Future:
    """:func:`solve_on_cluster` on a thread of its own: submit a job, ``result()`` waits for
    its answer (or raises what the job raised). Several may share one session."""
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="abcrl-job")
    future = pool.submit(solve_on_cluster, session, sim, settings, log, **options)
    pool.shutdown(wait=False)  # the thread ends with its job
    return future


def job_alive(session, job_id: str, timeout: float = 2.0) -> bool:
    """Whether some coordinator on the cluster holds the job's liveliness token now."""
    replies = session.liveliness().get(keys.alive("job", job_id), timeout=timeout)
    return any(reply.ok is not None for reply in replies)


class ClusterSolver:
    """A solver backend for the experiments: ``solver(sim, settings)`` runs one job there.

    Picklable (it holds only the endpoint): each process of a pool opens one
    session on first use and keeps it until it exits.
    """

    _session = None

    def __init__(self, endpoint: str) -> None:
        self.endpoint = endpoint

    def __call__(self, sim, settings) -> dict:
        if ClusterSolver._session is None:
            conf = client_config([self.endpoint], lease_ms=None)
            ClusterSolver._session = open_session(conf, self.endpoint)
            atexit.register(ClusterSolver._session.close)
        log = logging.getLogger("abcrl.experiments")
        log.setLevel(logging.WARNING)
        return solve_on_cluster(ClusterSolver._session, sim, settings, log)
