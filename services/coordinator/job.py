"""One job on the cluster: serve spec and leases, collect results, decide, plan.

The loop runs on one thread; zenoh callbacks only put what arrives on an inbox
queue (docs/algorithm.md#transport-notes). Acceptance is decided by
:class:`TicketLedger`, so the answer is the sequential ABC-RL's whatever the
workers do. Who works for the job is :class:`Members`' to know; asking the
planners is in :mod:`planning`.
"""

from __future__ import annotations

import logging
import queue
import secrets
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zenoh

from abcrl.files.journal import Journal, JournaledJob
from abcrl.net import keys
from abcrl.net.codec import ProtocolError
from abcrl.net.jobspec import job_to_wire
from abcrl.net.messages import (
    RESULTS_LOST,
    UNKNOWN_SAMPLER,
    decode,
    encode,
    policy_fields,
    spec_digest,
)
from abcrl.net.session import payload_bytes, payload_size, put
from abcrl.planning import Planned
from abcrl.policies import Policy
from abcrl.rejection import AbcResult, AbcSettings, check_early_rejection
from abcrl.services.common import DropLog, Inbox
from abcrl.services.coordinator import planning
from abcrl.services.coordinator.errors import JobCancelled, JobRefused, JobTimeout, JobUnsendable
from abcrl.services.coordinator.ledger import TicketLedger
from abcrl.services.coordinator.members import Members, WorkerWait
from abcrl.tickets import TicketJob

__all__ = ["ClusterJob", "JobCancelled", "JobRefused", "JobTimeout", "Progress"]

#: Most inbox items handled before the periodic checks run again.
BATCH = 512


def compile_hint(job: TicketJob, results_in: int) -> str:
    """What may explain a fast-engine job that never had a result: a sampler's first
    compile."""
    if job.engine != "fast" or results_in:
        return ""
    return (
        "; a sampler's first fast-engine job compiles its kernels (about 15 s a domain, "
        "once per machine: its log says so): a larger --timeout waits for it"
    )


def _refuse(item: tuple) -> None:
    """Answer a query the full inbox cannot take, so that its sender does not wait."""
    kind, obj = item
    if kind in ("spec", "lease"):
        obj.reply_err(b"busy: coordinator inbox full")
        obj.drop()


def new_job_id(owner: str | None = None) -> str:
    """A fresh job id; under ``owner``'s name when the coordinator has one (TLS)."""
    return keys.owned(f"job-{uuid.uuid4().hex[:12]}", owner)


@dataclass
class Progress:
    round: int
    epsilon: float
    tickets: int
    rate: float
    samplers: int
    scan: int
    accepted: int
    #: Under the nearest rule, the draws to wait for (N_sam); 0 under doubling.
    nearest_of: int = 0


def wire_spec(job_id: str, job: TicketJob) -> bytes:
    """The job spec as samplers receive it; JobUnsendable if it breaks the wire's limits."""
    try:
        return encode("job_spec", job_to_wire(job_id, job))
    except ProtocolError as exc:
        raise JobUnsendable(f"the job cannot be sent to workers: {exc.detail}") from None


class ClusterJob:
    """The coordinator side of one job on one zenoh session.

    :meth:`sample` serves the job's spec and leases until the ledger decides;
    :meth:`plan` asks the planners (abcrl.services.coordinator.planning). Every
    piece of state is made here.
    """

    def __init__(
        self,
        session: zenoh.Session,
        job: TicketJob,
        abc: AbcSettings,
        log: logging.Logger,
        *,
        job_id: str | None = None,
        timeout: float = 60.0,
        lease_seconds: float = 60.0,
        on_progress: Callable[[Progress], None] | None = None,
        journal: Journal | None = None,
        resume: JournaledJob | None = None,
        run_record: dict | None = None,
    ) -> None:
        """``timeout``: give up after this long with no sampler (or planner) alive, or no
        progress; ``journal``: where every ticket result is recorded as it arrives;
        ``resume``: what a journal holds of this job when it is being resumed;
        ``run_record``: what the journal needs to start the whole run again."""
        check_early_rejection(job, abc)
        self.session, self.job, self.abc, self.log = session, job, abc, log
        self.timeout, self.on_progress, self.journal = timeout, on_progress, journal
        self.job_id = resume.id if resume is not None else (job_id or new_job_id())
        self.drop = DropLog(log)
        self.spec_bytes = wire_spec(self.job_id, job)
        self.spec_digest = spec_digest(self.spec_bytes)
        #: In this job's plan requests and cancels: a cancel from anyone else stops nothing.
        self.plan_nonce = secrets.token_hex(16)
        self.ledger = TicketLedger(
            n_sam=abc.n_sam,
            epsilon=abc.epsilon,
            max_rounds=abc.max_rounds,
            n_params=job.prior.dim,
            lease_seconds=lease_seconds,
            accept=abc.accept,
            nearest=abc.nearest,
        )
        self.members = Members(log, self.ledger.release_worker)
        #: worker → why it will not run this job (samplers' refusals, planners' errors)
        self.refused: dict[str, str] = {}
        self.job_faults: set[str] = set()  # the refusers that blame the job's own code
        self._inbox = Inbox(self.drop, refuse=_refuse)
        self._cancelled = threading.Event()
        self._fresh_at = time.monotonic()  # when a ticket result last arrived (the watchdog)
        if resume is not None:
            if resume.spec != self.spec_bytes:
                raise ValueError(
                    f"job {self.job_id}: the journaled job spec differs from the one rebuilt "
                    "from its settings (another abcrl version?); it cannot be resumed"
                )
            self.ledger.preload(resume.results)
            log.info(  # an event, not a warning: abcrl run says it in its own words
                "job %s resumed: %d journaled tickets loaded", self.job_id, self.ledger.preloaded
            )
        elif journal is not None:
            journal.start(self.job_id, self.spec_bytes, run_record or {}, job.prior.dim)

    def cancel(self) -> None:
        """Make :meth:`sample` stop (from another thread) with JobCancelled."""
        self._cancelled.set()

    # -- ABC ----------------------------------------------------------------

    def sample(self) -> AbcResult:
        s, inbox, job = self.session, self._inbox, self.job_id
        self.members.watch(s, inbox)
        decls = [
            s.declare_queryable(
                keys.spec(job),
                lambda q: inbox.put(("spec", q), sender="spec", size=payload_size(q)),
            ),
            s.declare_queryable(
                keys.lease(job),
                lambda q: inbox.put(("lease", q), sender="lease", size=payload_size(q)),
            ),
            s.declare_subscriber(keys.results_all(job), self._on_result),
            s.declare_subscriber(
                keys.refused_all(job),
                lambda x: inbox.put(
                    ("refused", x), sender=keys.name_of(x.key_expr), size=payload_size(x)
                ),
            ),
        ]
        token = s.liveliness().declare_token(keys.alive("job", job))
        self.log.info("job %s announced", job)
        started = time.monotonic()
        self._fresh_at = started
        wait = WorkerWait("no sampler alive", self.timeout, self.log)
        last_progress = 0.0
        try:
            while self.ledger.decision is None:
                if self._cancelled.is_set():
                    raise JobCancelled(f"job {job} cancelled")
                now = self._pump(0.1)
                for lease in self.ledger.expire(now):
                    never = not self.ledger.workers[lease.worker].blocks
                    self.log.warning(
                        "lease %d [%d, %d) of %s timed out; handed out again%s",
                        lease.id,
                        lease.k0,
                        lease.k1,
                        lease.worker,
                        " (none of its results has arrived yet: a slow simulator or host, or "
                        "a router's ACL denying its results key)"
                        if never
                        else "",
                    )
                samplers = self.members.samplers
                able = samplers - self.members.silent - set(self.refused)
                if not able and samplers and samplers <= set(self.refused):
                    reasons = "; ".join(f"{n}: {r}" for n, r in sorted(self.refused.items()))
                    raise JobRefused(
                        f"every sampler refused job {job}: {reasons}",
                        job_fault=bool(self.job_faults & samplers),
                    )
                if able:
                    wait.found()
                    if now - self._fresh_at > self.timeout:
                        raise JobTimeout(
                            f"no ticket result for {self.timeout:g} s although {len(able)} "
                            f"sampler(s) are alive (job {job})"
                            + compile_hint(self.job, self.ledger.results_in)
                        )
                else:
                    wait.none(now, lambda: f"no sampler alive for {self.timeout:g} s (job {job})")
                    self._fresh_at = now  # waiting for samplers is not a lack of progress
                if self.on_progress is not None and now - last_progress > 0.5:
                    last_progress = now
                    self.on_progress(self._progress(now - started))
            decision = self.ledger.decision
            put(s, keys.done(job), encode("done", {"job": job, "ticket": decision.ticket}))
        finally:
            token.undeclare()
            # Answer what is still queued so that no worker waits for a timeout.
            self._answer_pending()
            for d in decls:
                d.undeclare()
        self.log.info("job %s: ticket %d accepted at ε=%g", job, decision.ticket, decision.epsilon)
        return AbcResult(
            ticket=decision.ticket,
            theta=decision.theta,
            distance=decision.distance,
            utility=decision.utility,
            epsilon=decision.epsilon,
            rounds=decision.rounds,
            tickets_simulated=self.ledger.results_in + self.ledger.preloaded,
            posterior=self.ledger.results(np.array(decision.samples, dtype=np.int64)),
            tickets=self.ledger.results(self.ledger.known_tickets()),
        )

    def _on_result(self, sample) -> None:
        name = keys.name_of(sample.key_expr)
        # A result from a worker holding a lease is never crowded out by others' floods.
        trusted = self.ledger.holding.get(name, 0) > 0
        self._inbox.put(("result", sample), sender=name, trusted=trusted, size=payload_size(sample))

    def _pump(self, wait: float) -> float:
        """Handle what arrived (a batch at most, waiting up to ``wait`` for the first), then
        the periodic membership checks; returns the time."""
        try:
            kind, obj = self._inbox.get(timeout=wait)
        except queue.Empty:
            kind = None
        handled = 0
        while kind is not None:
            self._handle(kind, obj, time.monotonic())
            handled += 1
            if handled >= BATCH:
                break
            try:
                kind, obj = self._inbox.get_nowait()
            except queue.Empty:
                kind = None
        now = time.monotonic()
        self.members.check(now)
        return now

    def _progress(self, elapsed: float) -> Progress:
        led = self.ledger
        return Progress(
            round=led.round,
            epsilon=led.epsilon_of(min(led.scan, led.limit - 1)),
            tickets=led.known(),
            rate=led.known() / max(elapsed, 1e-9),
            samplers=len(self.members.samplers),
            scan=led.scan,
            accepted=led.candidates() + (led.decision is not None),
            nearest_of=led.n_sam if led.nearest else 0,
        )

    def _answer_pending(self) -> None:
        """After the decision: answer queued queries at once, keep membership current."""
        while True:
            try:
                kind, obj = self._inbox.get_nowait()
            except queue.Empty:
                break
            if kind in ("spec", "lease"):
                self._handle(kind, obj, time.monotonic())
            elif kind in ("sampler", "planner"):
                self.members.token(kind, obj)
        self.members.check(time.monotonic())

    def _handle(self, kind: str, obj, now: float) -> None:
        if kind == "spec":
            obj.reply(obj.key_expr, self.spec_bytes)
            obj.drop()
        elif kind == "lease":
            self._lease(obj, now)
            obj.drop()
        elif kind == "result":
            # After the decision a result counts nowhere: the job's ticket count is taken
            # then, and planning's pumps would else add late ones to the workers' counts.
            if self.ledger.decision is None:
                self._result(obj, now)
        elif kind == "refused":
            self._refusal(obj)
        else:
            self.members.token(kind, obj)

    def _refusal(self, sample) -> None:
        try:
            _, msg = decode(payload_bytes(sample), "refusal")
            if msg["job"] != self.job_id or keys.name_of(sample.key_expr) != msg["worker"]:
                raise ProtocolError("field", "refusal for another job or under another name")
        except ProtocolError as exc:
            self.drop(exc.reason, f"refusal: {exc.detail}")
            return
        if msg["worker"] not in self.refused:
            self.refused[msg["worker"]] = msg["reason"]
            if msg.get("blame") == "job":
                self.job_faults.add(msg["worker"])
            # Said once: in the run's last line if every sampler refuses, else in the result.
            self.log.info("sampler %s refused the job: %s", msg["worker"], msg["reason"])
            self.ledger.release_worker(msg["worker"])

    def _lease(self, query: zenoh.Query, now: float) -> None:
        try:
            _, req = decode(payload_bytes(query), "lease_request")
            if req["job"] != self.job_id:
                raise ProtocolError("job", f"lease request for {req['job']!r}")
        except ProtocolError as exc:
            self.drop(exc.reason, f"lease request: {exc.detail}")
            query.reply_err(f"refused: {exc}".encode())
            return
        body = {"job": self.job_id, "status": "wait", "lease": 0, "k0": 0, "k1": 0}
        if self.ledger.decision is not None:
            body["status"] = "done"
        elif req["worker"] not in self.members.samplers:
            # Leases go to live samplers only: a made-up name gets nothing (and costs nothing).
            # Not counted as dropped: a sampler's first request can outrun its token.
            self.log.debug("lease request from %r: no live token", req["worker"])
            query.reply_err(
                f"{UNKNOWN_SAMPLER} no liveliness token of {req['worker']!r} has reached job "
                f"{self.job_id}'s coordinator (just started? else does the router's ACL deny "
                "it: is --name the name in its certificate?)".encode()
            )
            return
        elif req["worker"] in self.members.silent:
            pass  # a sampler called hung gets no lease until it beats again
        elif self.ledger.results_lost(req["worker"], req["sent"], now):
            query.reply_err(
                f"{RESULTS_LOST} no result of sampler {req['worker']} ever reached job "
                f"{self.job_id}'s coordinator: does the router's ACL deny its results key "
                "(is --name the name its certificate may publish under)?".encode()
            )
            return
        else:
            lease = self.ledger.issue(req["worker"], now, req["sent"])
            if lease is not None:
                body.update(status="lease", lease=lease.id, k0=lease.k0, k1=lease.k1)
        query.reply(query.key_expr, encode("lease", body))

    def _result(self, sample, now: float) -> None:
        try:
            _, msg = decode(payload_bytes(sample), "result")
            if msg["job"] != self.job_id:
                raise ProtocolError("job", f"result for {msg['job']!r}")
            if keys.name_of(sample.key_expr) != msg["worker"]:
                raise ProtocolError("field", "worker name in key and payload differ")
            if msg["spec"] != self.spec_digest:  # a spec some other session answered
                raise ProtocolError("spec", "tickets computed from another job spec")
            try:
                fresh, dup = self.ledger.record(
                    msg["lease"],
                    msg["worker"],
                    msg["k0"],
                    msg["k1"],
                    msg["theta"],
                    msg["utility"],
                    msg["distance"],
                    now,
                    complete=msg["complete"],
                    check_theta=self.job.simulator.check_theta,  # forged θ never reaches a planner
                )
            except KeyError:
                raise ProtocolError(
                    "lease", f"[{msg['k0']}, {msg['k1']}) was never leased as lease {msg['lease']}"
                ) from None
            except ValueError as exc:
                raise ProtocolError("field", str(exc)) from None
        except ProtocolError as exc:
            self.drop(exc.reason, f"result: {exc.detail}")
            return
        if fresh:
            self._fresh_at = now
        if fresh and self.journal is not None:
            idx = self.ledger.last_fresh
            self.journal.add(self.job_id, self.ledger.results(idx))
        if dup and not fresh:
            self.drop("duplicate", f"tickets [{msg['k0']}, {msg['k1']}) were already known")

    # -- planning -----------------------------------------------------------

    def plan(self, theta: np.ndarray, *, plan_timeout: float = 600.0, **how) -> Planned:
        """Ask live planners in turn until one answers (see :mod:`planning`); ``how``: the
        planner and its settings, as :func:`planning.plan_request` takes them."""
        request = planning.plan_request(self, theta, plan_timeout=plan_timeout, **how)
        return planning.plan(self, request, plan_timeout)

    def publish_policy(self, ticket: int, policy: Policy) -> None:
        body = {"job": self.job_id, "ticket": ticket, **policy_fields(policy)}
        put(self.session, keys.policy(self.job_id), encode("policy", body))

    def close(self) -> None:
        self.members.close()

    def workers(self) -> dict:
        return {
            name: {"tickets": st.tickets, "blocks": st.blocks}
            for name, st in sorted(self.ledger.workers.items())
        }
