"""One job on the cluster: serve spec and leases, collect results, decide, plan.

The loop runs on one thread; zenoh callbacks only put what arrives on an inbox
queue (DESIGN §4). Acceptance is decided by :class:`TicketLedger`, so the
answer is the sequential ABC-RL's whatever the workers do.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import zenoh

from abcrl import envs
from abcrl.files.journal import Journal, JournaledJob
from abcrl.lspi import LspiResult, LspiSettings
from abcrl.net import keys
from abcrl.net.codec import ProtocolError
from abcrl.net.jobspec import job_to_wire
from abcrl.net.messages import (
    PLAN_NOT_ALLOWED,
    RESULTS_LOST,
    UNKNOWN_SAMPLER,
    decode,
    encode,
    policy_fields,
    policy_of,
)
from abcrl.net.session import payload_bytes, put
from abcrl.plain import to_plain
from abcrl.policies import LinearGreedyPolicy
from abcrl.rejection import AbcResult, AbcSettings, check_early_rejection
from abcrl.services.common import SILENT_AFTER_SECONDS, DropLog, Inbox
from abcrl.services.coordinator.ledger import TicketLedger
from abcrl.tickets import TicketJob

#: Waiting this long for a worker role is normal (processes starting up).
QUIET_WAIT = 2.0
#: A worker whose liveliness token comes back within this long never left: a
#: router restart drops and re-declares every token, and clients take a few
#: seconds to reconnect. Its leases are handed out again at once regardless.
MEMBERSHIP_DEBOUNCE = 6.0
#: A planner works on one thread with its heartbeat on another; under a heavy
#: plan on a loaded host its beats can lag, so it is called hung later than a sampler.
PLANNER_SILENT_AFTER = 5.0
#: How long to leave a planner that said "busy" before asking it again.
BUSY_RETRY = 1.0
#: Most inbox items handled before the periodic checks run again.
BATCH = 512


def _refuse(item: tuple) -> None:
    """Answer a query the full inbox cannot take, so that its sender does not wait."""
    kind, obj = item
    if kind in ("spec", "lease"):
        obj.reply_err(b"busy: coordinator inbox full")
        obj.drop()


class JobTimeout(RuntimeError):
    """No progress for longer than the timeout: no worker of a needed role, or none answering."""


class JobRefused(RuntimeError):
    """Every worker of a needed role refused the job (e.g. its simulator is not allowed)."""


class JobCancelled(RuntimeError):
    """:meth:`ClusterJob.cancel` was called while the job ran."""


def new_job_id() -> str:
    return f"job-{uuid.uuid4().hex[:12]}"


@dataclass
class Progress:
    round: int
    epsilon: float
    tickets: int
    rate: float
    samplers: int
    scan: int
    accepted: int


@dataclass
class ClusterJob:
    """The coordinator side of one job on one zenoh session."""

    session: zenoh.Session
    job: TicketJob
    abc: AbcSettings
    log: logging.Logger
    job_id: str = field(default_factory=new_job_id)
    timeout: float = 60.0  # give up after this long with no sampler (or planner) alive
    lease_seconds: float = 60.0
    on_progress: Callable[[Progress], None] | None = None
    #: Where every ticket result is recorded as it arrives (None: nowhere).
    journal: Journal | None = None
    #: What a journal holds of this job when it is being resumed.
    resume: JournaledJob | None = None
    #: What the journal needs to start the whole run again (env, settings, data).
    run_record: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_early_rejection(self.job, self.abc)
        self.drop = DropLog(self.log)
        if self.resume is not None:
            self.job_id = self.resume.id
        self.spec_bytes = encode("job_spec", job_to_wire(self.job_id, self.job))
        self.ledger = TicketLedger(
            n_sam=self.abc.n_sam,
            epsilon=self.abc.epsilon,
            max_rounds=self.abc.max_rounds,
            n_params=self.job.prior.dim,
            lease_seconds=self.lease_seconds,
            accept=self.abc.accept,
        )
        if self.resume is not None:
            if self.resume.spec != self.spec_bytes:
                raise ValueError(
                    f"job {self.job_id}: the journaled job spec differs from the one rebuilt "
                    "from its settings (another abcrl version?); it cannot be resumed"
                )
            r = self.resume
            self.ledger.preload(r.results)
            self.log.warning(
                "job %s resumed: %d journaled tickets loaded", self.job_id, self.ledger.preloaded
            )
        elif self.journal is not None:
            self.journal.start(self.job_id, self.spec_bytes, self.run_record, self.job.prior.dim)
        self.samplers: set[str] = set()
        self.planners: set[str] = set()
        #: Workers alive by liveliness but without a heartbeat for their role's limit.
        self.silent: set[str] = set()
        #: worker → when its last heartbeat arrived; written by zenoh's threads for
        #: members only (a heartbeat is only "not hung": the newest one is all that counts).
        self._last_beat: dict[str, float] = {}
        #: (role, name) → when its liveliness token went away (debounced).
        self._leaving: dict[tuple[str, str], float] = {}
        #: worker → why it will not run this job (samplers' refusals, planners' errors)
        self.refused: dict[str, str] = {}
        self._inbox = Inbox(self.drop, refuse=_refuse)
        self._cancelled = threading.Event()
        self._members: list = []

    def cancel(self) -> None:
        """Make :meth:`sample` stop (from another thread) with JobCancelled."""
        self._cancelled.set()

    # -- ABC ----------------------------------------------------------------

    def sample(self) -> AbcResult:
        s, inbox, job = self.session, self._inbox, self.job_id
        self._watch_members()
        decls = [
            s.declare_queryable(keys.spec(job), lambda q: inbox.put(("spec", q), sender="spec")),
            s.declare_queryable(keys.lease(job), lambda q: inbox.put(("lease", q), sender="lease")),
            s.declare_subscriber(keys.results_all(job), self._on_result),
            s.declare_subscriber(
                keys.refused_all(job),
                lambda x: inbox.put(("refused", x), sender=keys.name_of(x.key_expr)),
            ),
        ]
        token = s.liveliness().declare_token(keys.alive("job", job))
        self.log.info("job %s announced", job)
        started = time.monotonic()
        alone_since: float | None = started
        self._fresh_at = started  # when a ticket result last arrived (no-progress watchdog)
        warned = False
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
                        " (none of its results ever arrived: is its results key denied by "
                        "the router's ACL? it gets no more leases until one does)"
                        if never
                        else "",
                    )
                able = self.samplers - self.silent - set(self.refused)
                if not able and self.samplers and self.samplers <= set(self.refused):
                    reasons = "; ".join(f"{n}: {r}" for n, r in sorted(self.refused.items()))
                    raise JobRefused(f"every sampler refused job {job}: {reasons}")
                if able:
                    alone_since, warned = None, False
                    if now - self._fresh_at > self.timeout:
                        raise JobTimeout(
                            f"no ticket result for {self.timeout:g} s although {len(able)} "
                            f"sampler(s) are alive (job {job})"
                        )
                else:
                    if alone_since is None:
                        alone_since = now
                    if not warned and now - alone_since > QUIET_WAIT:
                        warned = True
                        self.log.warning("no sampler alive; waiting up to %g s", self.timeout)
                    if now - alone_since > self.timeout:
                        raise JobTimeout(f"no sampler alive for {self.timeout:g} s (job {job})")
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

    def _watch_members(self) -> None:
        """Membership and heartbeats of both roles, kept until :meth:`close` (plans need them)."""
        if self._members:
            return
        s, inbox = self.session, self._inbox
        self._members = [
            s.liveliness().declare_subscriber(
                keys.alive_all(role),
                lambda x, role=role: inbox.put((role, x), always=True),
                history=True,
            )
            for role in ("sampler", "planner")
        ]
        for role in ("sampler", "planner"):
            self._members.append(s.declare_subscriber(keys.heartbeat_all(role), self._on_beat))

    def _on_beat(self, sample) -> None:
        """On zenoh's thread: note the time for a member; everything else is ignored at once."""
        name = keys.name_of(sample.key_expr)
        if name in self.samplers or name in self.planners:  # only members: names cost memory
            self._last_beat[name] = time.monotonic()

    def _on_result(self, sample) -> None:
        name = keys.name_of(sample.key_expr)
        # A result from a worker holding a lease is never crowded out by others' floods.
        trusted = self.ledger.holding.get(name, 0) > 0
        self._inbox.put(("result", sample), sender=name, trusted=trusted)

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
        self._check_heartbeats(now)
        self._settle_members(now)
        return now

    def _progress(self, elapsed: float) -> Progress:
        led = self.ledger
        return Progress(
            round=led.round,
            epsilon=led.epsilon_of(min(led.scan, led.limit - 1)),
            tickets=led.known(),
            rate=led.known() / max(elapsed, 1e-9),
            samplers=len(self.samplers),
            scan=led.scan,
            accepted=led.candidates() + (led.decision is not None),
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
                self._member(kind, obj)
        now = time.monotonic()
        self._check_heartbeats(now)
        self._settle_members(now)

    def _handle(self, kind: str, obj, now: float) -> None:
        if kind == "spec":
            obj.reply(obj.key_expr, self.spec_bytes)
            obj.drop()
        elif kind == "lease":
            self._lease(obj, now)
            obj.drop()
        elif kind == "result":
            self._result(obj, now)
        elif kind == "refused":
            self._refusal(obj)
        else:
            self._member(kind, obj)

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
            # Said once: in the run's last line if every sampler refuses, else in the result.
            self.log.info("sampler %s refused the job: %s", msg["worker"], msg["reason"])
            self.ledger.release_worker(msg["worker"])

    def _check_heartbeats(self, now: float) -> None:
        """Hand a hung sampler's leases to the others (its late results become duplicates);
        a hung planner is not asked (and what it was asked is given up)."""
        for role, members, limit in (
            ("sampler", self.samplers, SILENT_AFTER_SECONDS),
            ("planner", self.planners, PLANNER_SILENT_AFTER),
        ):
            for name in members:
                quiet = now - self._last_beat.setdefault(name, now)
                if name in self.silent:
                    if quiet <= limit:
                        self.silent.discard(name)
                        self.log.warning("%s %s is beating again", role, name)
                    continue
                if quiet > limit:
                    self.silent.add(name)
                    n = self.ledger.release_worker(name) if role == "sampler" else 0
                    self.log.warning(
                        "%s %s silent for %.1f s (hung?); %d lease(s) back to the pool",
                        role,
                        name,
                        quiet,
                        n,
                    )

    def _member(self, role: str, sample) -> None:
        name = keys.name_of(sample.key_expr)
        members = self.samplers if role == "sampler" else self.planners
        now = time.monotonic()
        if sample.kind == zenoh.SampleKind.PUT:
            gone_at = self._leaving.pop((role, name), None)
            if gone_at is not None:
                self.log.warning("%s %s is back after %.1f s", role, name, now - gone_at)
            elif name not in members:
                self.log.info("%s %s joined", role, name)
            members.add(name)
            return
        if name not in members or (role, name) in self._leaving:
            return
        self._leaving[(role, name)] = now
        if role == "sampler":
            n = self.ledger.release_worker(name)
            self.log.warning("sampler %s gone; %d lease(s) back to the pool", name, n)
        else:
            self.log.warning("planner %s gone", name)

    def _settle_members(self, now: float) -> None:
        """Workers gone for longer than MEMBERSHIP_DEBOUNCE have left."""
        for (role, name), gone_at in list(self._leaving.items()):
            if now - gone_at > MEMBERSHIP_DEBOUNCE:
                del self._leaving[(role, name)]
                (self.samplers if role == "sampler" else self.planners).discard(name)
                self.silent.discard(name)
                self._last_beat.pop(name, None)
                self.log.warning("%s %s left", role, name)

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
        elif req["worker"] not in self.samplers:
            # Leases go to live samplers only: a made-up name gets nothing (and costs nothing).
            # Not counted as dropped: a sampler's first request can outrun its token.
            self.log.debug("lease request from %r: no live token", req["worker"])
            query.reply_err(
                f"{UNKNOWN_SAMPLER} no liveliness token of {req['worker']!r} has reached job "
                f"{self.job_id}'s coordinator (just started? else does the router's ACL deny "
                "it: is --name the name in its certificate?)".encode()
            )
            return
        elif req["worker"] in self.silent:
            pass  # a sampler called hung gets no lease until it beats again
        elif self.ledger.results_lost(req["worker"]):
            query.reply_err(
                f"{RESULTS_LOST} no result of sampler {req['worker']} ever reached job "
                f"{self.job_id}'s coordinator: does the router's ACL deny its results key "
                "(is --name the name its certificate may publish under)?".encode()
            )
            return
        else:
            lease = self.ledger.issue(req["worker"], now)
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

    def plan(
        self,
        theta: np.ndarray,
        *,
        n_rol: int,
        horizon: int,
        seed: int,
        settings: LspiSettings,
        plan_timeout: float = 600.0,
    ) -> LspiResult:
        """Ask live planners in turn until one answers.

        A planner that fails, dies, hangs or outlives ``plan_timeout`` is not asked
        again for this job (unless it leaves and comes back); with none left to ask
        the job waits up to ``timeout`` for one, then raises JobTimeout.
        """
        body = {
            "job": self.job_id,
            "simulator": envs.spec_of(self.job.simulator),
            "theta": np.asarray(theta, dtype=np.float64),
            "n_rol": n_rol,
            "horizon": horizon,
            "seed": seed,
            "lspi": to_plain(settings),
        }
        config = envs.config_of(self.job.simulator)
        if config is not None:
            body["simulator_config"] = config
        body["deadline"] = min(float(plan_timeout), 86_400.0)
        request = encode("plan_request", body)
        #: planner → why it will not be asked again for this job (failed, timed out, gone)
        failed: dict[str, str] = {}
        busy_until: dict[str, float] = {}
        idle_since = time.monotonic()  # since no planner has been working on this plan
        warned = False
        while True:
            now = self._pump(0.0)
            if self._cancelled.is_set():
                raise JobCancelled(f"job {self.job_id} cancelled")
            for name in list(failed):  # a planner that left and came back is asked again
                if name not in self.planners:
                    del failed[name]
            live = self.planners - self.silent
            if live and live <= set(self.refused):
                reasons = "; ".join(f"{n}: {self.refused[n]}" for n in sorted(live))
                raise JobRefused(f"every planner refused job {self.job_id}: {reasons}")
            candidates = sorted(
                n
                for n in live - set(failed) - set(self.refused)
                if busy_until.get(n, 0.0) <= now and ("planner", n) not in self._leaving
            )
            if not candidates:
                if now - idle_since > self.timeout:
                    why = "; ".join(f"{n}: {r}" for n, r in sorted(failed.items()))
                    raise JobTimeout(
                        f"no planner answered job {self.job_id} for {self.timeout:g} s"
                        + (f" ({why})" if why else " (none alive)")
                    )
                if not warned and now - idle_since > QUIET_WAIT:
                    warned = True  # planners just starting up are not worth a warning
                    self.log.warning("no planner available; waiting up to %g s", self.timeout)
                self._pump(0.1)
                continue
            name = candidates[0]
            outcome = self._ask_planner(name, request, plan_timeout)
            if isinstance(outcome, LspiResult):
                return outcome
            kind, why = outcome
            if kind == "busy":
                busy_until[name] = time.monotonic() + BUSY_RETRY
            else:
                failed[name] = why
                idle_since = time.monotonic()

    def _ask_planner(
        self, name: str, request: bytes, plan_timeout: float
    ) -> LspiResult | tuple[str, str]:
        """One request to one planner: its plan, or (``busy``|``failed``, why).

        The coordinator keeps handling membership and heartbeats meanwhile: a
        planner that dies or hangs is given up at once, and a request given up for
        any reason is cancelled on the planner so that it stops computing.
        """
        self.log.info("asking planner %s", name)
        replies: queue.SimpleQueue = queue.SimpleQueue()
        self.session.get(
            keys.plan(name, self.job_id),
            handler=zenoh.handlers.Callback(replies.put, lambda: replies.put(None)),
            payload=request,
            timeout=plan_timeout,
        )
        deadline = time.monotonic() + plan_timeout
        while True:
            try:  # a short wait keeps this thread responsive to signals and members
                reply = replies.get(timeout=0.1)
            except queue.Empty:
                reply = False
            now = self._pump(0.0)
            if reply is False:
                why = self._why_give_up(name, now > deadline, plan_timeout)
                if why is None:
                    continue
                self._cancel_plan(name)
                self.log.warning("planner %s given up: %s", name, why)
                return ("failed", why)
            if reply is None:
                why = f"no answer within --plan-timeout {plan_timeout:g} s (died?)"
                self._cancel_plan(name)
                self.log.warning("planner %s gave no answer (died or timed out)", name)
                return ("failed", why)
            if reply.ok is None:
                why = payload_bytes(reply.err)[:1000].decode(errors="replace")
                if why.startswith(PLAN_NOT_ALLOWED):  # it never will: do not ask it again
                    self.refused[name] = why[len(PLAN_NOT_ALLOWED) :].strip()
                    self.log.info("planner %s refused: %s", name, why[:200])  # said at the end
                    return ("failed", why)
                if why.startswith("busy"):
                    return ("busy", why)
                self.log.warning("planner %s failed: %s", name, why[:200])
                return ("failed", why)
            try:
                _, msg = decode(payload_bytes(reply.ok), "plan_reply")
                if msg["job"] != self.job_id:
                    raise ProtocolError("job", f"plan for {msg['job']!r}")
                policy = policy_of(msg)
            except (ProtocolError, ValueError) as exc:
                self.drop(getattr(exc, "reason", "field"), f"plan reply: {exc}")
                continue
            return LspiResult(policy, msg["iterations"], msg["converged"])

    def _why_give_up(self, name: str, late: bool, plan_timeout: float) -> str | None:
        """Why to stop waiting for planner ``name`` now, or None to go on waiting."""
        if name not in self.planners or ("planner", name) in self._leaving:
            return "gone"
        if name in self.silent:
            return "silent (hung?)"
        if late:
            return f"no answer within --plan-timeout {plan_timeout:g} s"
        if self._cancelled.is_set():
            return "cancelled"
        return None

    def _cancel_plan(self, name: str) -> None:
        """Tell a planner nobody waits for this job's plan (it stops between LSPI iterations)."""
        put(self.session, keys.cancel(name, self.job_id), encode("cancel", {"job": self.job_id}))

    def publish_policy(self, ticket: int, policy: LinearGreedyPolicy) -> None:
        put(
            self.session,
            keys.policy(self.job_id),
            encode(
                "policy",
                {"job": self.job_id, "ticket": ticket, **policy_fields(policy)},
            ),
        )

    def close(self) -> None:
        for d in self._members:
            d.undeclare()
        self._members = []

    def workers(self) -> dict:
        return {
            name: {"tickets": st.tickets, "blocks": st.blocks}
            for name, st in sorted(self.ledger.workers.items())
        }
