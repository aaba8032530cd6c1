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
from abcrl.services.common import SILENT_AFTER_SECONDS, DropLog, Inbox
from abcrl.services.coordinator.ledger import TicketLedger

from abcrl import envs
from abcrl.abc import AbcResult, AbcSettings, check_early_rejection
from abcrl.basis import RBFBasis
from abcrl.journal import Journal, JournaledJob
from abcrl.lspi import LspiResult, LspiSettings
from abcrl.net import keys
from abcrl.net.codec import ProtocolError
from abcrl.net.jobspec import job_to_wire
from abcrl.net.messages import PLAN_NOT_ALLOWED, decode, encode
from abcrl.net.session import payload_bytes, put
from abcrl.policies import LinearGreedyPolicy
from abcrl.tickets import TicketJob

#: Waiting this long for a worker role is normal (processes starting up).
QUIET_WAIT = 2.0
#: A worker whose liveliness token comes back within this long never left: a
#: router restart drops and re-declares every token, and clients take a few
#: seconds to reconnect. Its leases are handed out again at once regardless.
MEMBERSHIP_DEBOUNCE = 6.0


def _refuse(item: tuple) -> None:
    """Answer a query the full inbox cannot take, so that its sender does not wait."""
    kind, obj = item
    if kind in ("spec", "lease"):
        obj.reply_err(b"busy: coordinator inbox full")
        obj.drop()


class JobTimeout(RuntimeError):
    """No worker of a needed role was alive for longer than the timeout."""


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
        #: Samplers alive by liveliness but without a heartbeat for SILENT_AFTER_SECONDS.
        self.silent: set[str] = set()
        self._last_beat: dict[str, float] = {}
        #: (role, name) → when its liveliness token went away (debounced).
        self._leaving: dict[tuple[str, str], float] = {}
        #: worker → why it will not run this job (samplers' refusals, planners' errors)
        self.refused: dict[str, str] = {}
        self._inbox = Inbox(self.drop, refuse=_refuse)
        self._cancelled = threading.Event()

    def cancel(self) -> None:
        """Make :meth:`sample` stop (from another thread) with JobCancelled."""
        self._cancelled.set()

    # -- ABC ----------------------------------------------------------------

    def sample(self) -> AbcResult:
        s, inbox, job = self.session, self._inbox, self.job_id
        decls = [
            s.declare_queryable(keys.spec(job), lambda q: inbox.put(("spec", q))),
            s.declare_queryable(keys.lease(job), lambda q: inbox.put(("lease", q))),
            s.declare_subscriber(keys.results_all(job), lambda x: inbox.put(("result", x))),
            s.declare_subscriber(keys.heartbeat_all("sampler"), lambda x: inbox.put(("beat", x))),
            s.declare_subscriber(keys.refused_all(job), lambda x: inbox.put(("refused", x))),
            s.liveliness().declare_subscriber(
                keys.alive_all("sampler"),
                lambda x: inbox.put(("sampler", x), always=True),
                history=True,
            ),
            s.liveliness().declare_subscriber(
                keys.alive_all("planner"),
                lambda x: inbox.put(("planner", x), always=True),
                history=True,
            ),
        ]
        token = s.liveliness().declare_token(keys.alive("job", job))
        self.log.info("job %s announced", job)
        started = time.monotonic()
        alone_since: float | None = started
        warned = False
        last_progress = 0.0
        try:
            while self.ledger.decision is None:
                if self._cancelled.is_set():
                    raise JobCancelled(f"job {job} cancelled")
                try:
                    kind, obj = inbox.get(timeout=0.1)
                except queue.Empty:
                    kind, obj = None, None
                now = time.monotonic()
                if kind is not None:
                    self._handle(kind, obj, now)
                for lease in self.ledger.expire(now):
                    self.log.warning(
                        "lease %d [%d, %d) of %s timed out; handed out again",
                        lease.id,
                        lease.k0,
                        lease.k1,
                        lease.worker,
                    )
                self._check_heartbeats(now)
                self._settle_members(now)
                able = self.samplers - self.silent - set(self.refused)
                if not able and self.samplers and self.samplers <= set(self.refused):
                    reasons = "; ".join(f"{n}: {r}" for n, r in sorted(self.refused.items()))
                    raise JobRefused(f"every sampler refused job {job}: {reasons}")
                if able:
                    alone_since, warned = None, False
                else:
                    if alone_since is None:
                        alone_since = now
                    if not warned and now - alone_since > QUIET_WAIT:
                        warned = True
                        self.log.warning("no sampler alive; waiting up to %g s", self.timeout)
                    if now - alone_since > self.timeout:
                        raise JobTimeout(f"no sampler alive for {self.timeout:g} s (job {job})")
                if self.on_progress is not None and now - last_progress > 0.5:
                    last_progress = now
                    self.on_progress(self._progress(now - started))
            decision = self.ledger.decision
            put(s, keys.done(job), encode("done", {"job": job, "ticket": decision.ticket}))
        finally:
            token.undeclare()
            # Answer what is still queued so that no worker waits for a timeout.
            self._answer_pending()
            for d in decls[:5]:
                d.undeclare()
            self._members = decls[5:]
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
        while True:
            try:
                kind, obj = self._inbox.get_nowait()
            except queue.Empty:
                return
            if kind in ("spec", "lease"):
                self._handle(kind, obj, time.monotonic())
            elif kind in ("sampler", "planner"):
                self._member(kind, obj)
        self._settle_members(time.monotonic())

    def _handle(self, kind: str, obj, now: float) -> None:
        if kind == "spec":
            obj.reply(obj.key_expr, self.spec_bytes)
            obj.drop()
        elif kind == "lease":
            self._lease(obj, now)
            obj.drop()
        elif kind == "result":
            self._result(obj, now)
        elif kind == "beat":
            self._beat(obj, now)
        elif kind == "refused":
            self._refusal(obj)
        else:
            self._member(kind, obj)

    def _beat(self, sample, now: float) -> None:
        try:
            _, msg = decode(payload_bytes(sample), "heartbeat")
        except ProtocolError as exc:
            self.drop(exc.reason, f"heartbeat: {exc.detail}")
            return
        name = msg["worker"]
        if keys.name_of(sample.key_expr) != name:
            self.drop("field", "worker name in heartbeat key and payload differ")
            return
        if name not in self.samplers:  # only members are tracked: names cost memory
            return
        self._last_beat[name] = now
        if name in self.silent:
            self.silent.discard(name)
            self.log.warning("sampler %s is beating again", name)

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
        """Hand a hung sampler's leases to the others (its late results become duplicates)."""
        for name in self.samplers - self.silent:
            quiet = now - self._last_beat.setdefault(name, now)
            if quiet > SILENT_AFTER_SECONDS:
                self.silent.add(name)
                n = self.ledger.release_worker(name)
                self.log.warning(
                    "sampler %s silent for %.1f s (hung?); %d lease(s) back to the pool",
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
                if role == "sampler":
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
        """Ask live planners in turn until one answers; wait (up to ``timeout``) for one."""
        body = {
            "job": self.job_id,
            "simulator": envs.spec_of(self.job.simulator),
            "theta": np.asarray(theta, dtype=np.float64),
            "n_rol": n_rol,
            "horizon": horizon,
            "seed": seed,
            "lspi": {
                "gamma": settings.gamma,
                "max_iterations": settings.max_iterations,
                "tolerance": settings.tolerance,
                "ridge": settings.ridge,
                "rbf_per_dim": settings.rbf_per_dim,
                "select_episodes": settings.select_episodes,
                "select_iterates": settings.select_iterates,
            },
        }
        config = envs.config_of(self.job.simulator)
        if config is not None:
            body["simulator_config"] = config
        request = encode("plan_request", body)
        failed: set[str] = set()
        alone_since: float | None = None
        while True:
            self._answer_pending()
            candidates = sorted(self.planners - failed - set(self.refused))
            if not candidates and self.planners and self.planners <= set(self.refused):
                reasons = "; ".join(f"{n}: {self.refused[n]}" for n in sorted(self.planners))
                raise JobRefused(f"every planner refused job {self.job_id}: {reasons}")
            if not candidates:
                if failed and self.planners:
                    failed.clear()  # every live planner failed once: try them again
                    time.sleep(0.5)
                    continue
                now = time.monotonic()
                if alone_since is None:
                    alone_since, warned = now, False
                elif not warned and now - alone_since > QUIET_WAIT:
                    warned = True  # planners just starting up are not worth a warning
                    self.log.warning("no planner alive; waiting up to %g s", self.timeout)
                elif now - alone_since > self.timeout:
                    raise JobTimeout(f"no planner alive for {self.timeout:g} s (job {self.job_id})")
                time.sleep(0.1)
                continue
            alone_since = None
            name = candidates[0]
            result = self._ask_planner(name, request, plan_timeout)
            if result is not None:
                return result
            failed.add(name)

    def _ask_planner(self, name: str, request: bytes, plan_timeout: float) -> LspiResult | None:
        self.log.info("asking planner %s", name)
        replies: queue.SimpleQueue = queue.SimpleQueue()
        self.session.get(
            keys.plan(name, self.job_id),
            handler=zenoh.handlers.Callback(replies.put, lambda: replies.put(None)),
            payload=request,
            timeout=plan_timeout,
        )
        while True:
            try:  # a short wait keeps this thread responsive to signals
                reply = replies.get(timeout=0.2)
            except queue.Empty:
                continue
            if reply is None:
                self.log.warning("planner %s gave no answer (died or timed out)", name)
                return None
            if reply.ok is None:
                why = payload_bytes(reply.err)[:1000].decode(errors="replace")
                if why.startswith(PLAN_NOT_ALLOWED):  # it never will: do not ask it again
                    self.refused[name] = why[len(PLAN_NOT_ALLOWED) :].strip()
                    self.log.info("planner %s refused: %s", name, why[:200])  # said at the end
                else:
                    self.log.warning("planner %s failed: %s", name, why[:200])
                continue
            try:
                _, msg = decode(payload_bytes(reply.ok), "plan_reply")
                if msg["job"] != self.job_id:
                    raise ProtocolError("job", f"plan for {msg['job']!r}")
                basis = RBFBasis(
                    np.array(msg["basis"]["low"]), np.array(msg["basis"]["high"]), msg["basis"]["k"]
                )
                policy = LinearGreedyPolicy(basis, msg["weights"])
            except (ProtocolError, ValueError) as exc:
                self.drop(getattr(exc, "reason", "field"), f"plan reply: {exc}")
                continue
            return LspiResult(policy, msg["iterations"], msg["converged"])

    def publish_policy(self, ticket: int, policy: LinearGreedyPolicy) -> None:
        put(
            self.session,
            keys.policy(self.job_id),
            encode(
                "policy",
                {
                    "job": self.job_id,
                    "ticket": ticket,
                    "basis": policy.basis.to_dict(),
                    "weights": np.asarray(policy.weights),
                },
            ),
        )

    def close(self) -> None:
        for d in getattr(self, "_members", []):
            d.undeclare()

    def workers(self) -> dict:
        return {
            name: {"tickets": st.tickets, "blocks": st.blocks}
            for name, st in sorted(self.ledger.workers.items())
        }
