"""The sampler loop: find jobs, pull leases, compute blocks, publish results.

Jobs are discovered through their liveliness tokens (``alive/job/*``); a job
whose token goes away is dropped, also in the middle of a lease (checked
between passes). A ``done`` message only prompts the sampler to ask the job's
own lease queryable at once: anyone can publish ``done``, only the job's
coordinator answers its leases. Each pass is one call of the core's
:func:`abcrl.tickets.compute_tickets`; a job whose spec or simulator fails is
refused, and the sampler goes on serving every other job.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

import zenoh

from abcrl.allow import BUILT_INS, Allow, NotAllowed
from abcrl.code_id import code_id, mismatch
from abcrl.kernels.engine import warm as warm_kernels
from abcrl.net import keys
from abcrl.net.codec import ProtocolError
from abcrl.net.jobspec import job_from_wire
from abcrl.net.messages import RESULTS_LOST, UNKNOWN_SAMPLER, decode, encode, spec_digest
from abcrl.net.session import payload_bytes, publisher, put
from abcrl.services.common import Heartbeat, Worker
from abcrl.services.sampler.passes import LeaseAbandoned, compute_in_passes
from abcrl.tickets import NonFiniteTickets, TicketJob, check_finite

QUERY_TIMEOUT = 5.0
#: How long the coordinator may not know our token before that is worth an error line.
UNKNOWN_WARNING_AFTER = 3.0
IDLE_SLEEP = 0.02
#: Longest pause before asking a silent coordinator again.
MAX_BACKOFF = 8.0
#: How long a new job's results publisher may wait for its coordinator's subscriber.
MATCH_SECONDS = 2.0


@dataclass
class Asking:
    """A query to a job's coordinator in flight: zenoh's thread fills it, nobody waits."""

    kind: str  # the message kind of the answer: "job_spec" or "lease"
    replies: list = field(default_factory=list)
    #: The answer's bytes, as :meth:`Sampler._first_answer` took it (a spec's digest).
    raw: bytes = b""
    done: threading.Event = field(default_factory=threading.Event)


@dataclass
class JobState:
    job: TicketJob | None = None
    refused: bool = False
    publisher: zenoh.Publisher | None = None
    #: When the spec arrived: leases are asked for once the coordinator hears our
    #: results key (the first put after declaring can be missed:
    #: docs/algorithm.md#transport-notes) or MATCH_SECONDS later.
    spec_at: float = 0.0
    wait_until: float = 0.0
    tickets: int = 0
    #: Result messages published: lease requests say it, so that a coordinator can tell
    #: a slow first lease (nothing sent yet) from results that never reach it.
    sent: int = 0
    #: Its coordinator's last lease answer was "wait": nothing to wait for between passes.
    idle: bool = False
    #: Seconds of this sampler spent on the job: computing its leases, and waiting for its
    #: next lease while another job's was ready. The least-served job's lease goes next.
    used: float = 0.0
    #: Since when its coordinator says it knows no token of ours (None: it does).
    unknown_since: float | None = None
    #: Queries in a row its coordinator left unanswered (stopped, overloaded, gone).
    silent: int = 0
    asking: Asking | None = None
    #: A lease received and waiting for its turn; a lease being computed (busy).
    lease: dict | None = None
    busy: bool = False
    #: spec_digest of the spec the job was built from: every result says it.
    digest: str = ""


class Sampler(Worker):
    """Serves every announced job, one lease at a time, the least-served job first.

    Queries to coordinators never block the loop: a coordinator that is
    stopped, slow or fake (a token and a queryable that never answers) costs
    the others nothing. Between two passes of a lease, another job's lease is
    computed, so a heavy job delays the others by one pass at most.
    """

    def __init__(
        self,
        session: zenoh.Session,
        name: str,
        log: logging.Logger,
        allow: Allow = BUILT_INS,
    ) -> None:
        super().__init__(session, name, log, allow)
        self.jobs: dict[str, JobState] = {}
        self._yielding = False  # serving other jobs between two passes of a lease
        self._wake = threading.Event()  # set when a query is over: no idle sleep then
        self._pass_started = 0.0  # when the pass of the lease being computed began
        self._yield_seconds = 0.0  # time spent serving other jobs between passes, in all
        #: The job whose lease on its way was waited for (another's was ready), and since when.
        self._waiting_for: tuple[str, float] | None = None
        self._warming = False  # the fast engine's kernels: loaded on its first job

    def run(self, stop: threading.Event) -> None:
        s = self.session
        token = s.liveliness().declare_token(keys.alive("sampler", self.name))
        job_events = s.liveliness().declare_subscriber(keys.alive_all("job"), history=True)
        done_events = s.declare_subscriber(keys.DONE_ALL)
        self._events = (job_events, done_events)
        self._stop = stop
        self.log.info("sampler %s ready (abcrl code %s)", self.name, code_id())
        try:
            with Heartbeat(s, "sampler", self.name):
                while not stop.is_set():
                    self._drain(job_events, done_events)
                    if not self._work_once():
                        self._wake.wait(IDLE_SLEEP)
                        self._wake.clear()
        finally:
            for state in self.jobs.values():
                if state.publisher is not None:
                    state.publisher.undeclare()
            done_events.undeclare()
            job_events.undeclare()
            token.undeclare()

    def _warm(self, first: type) -> None:
        """Load the fast engine's kernels (numba: ~120 MB a process, so only once a fast
        job comes), compiling them once per machine (~15 s a domain, then cached), the
        job's domain (``first``) first: its leases wait for that one only."""
        try:
            seconds = warm_kernels(first)
        except Exception as exc:  # a broken numba install: fast jobs will say so themselves
            self.log.warning("fast engine's kernels did not compile: %s", exc)
            return
        if seconds > 1.0:  # compiled, not loaded from the cache: worth a line
            self.log.info("fast engine's kernels compiled in %.0f s (cached from now on)", seconds)

    def _drain(self, job_events, done_events) -> None:
        while (sample := job_events.try_recv()) is not None:
            job = keys.name_of(sample.key_expr)
            if sample.kind == zenoh.SampleKind.PUT:
                if job not in self.jobs:
                    self.log.info("job %s announced", job)
                    # A new job starts level with the least-served one, not ahead of all.
                    start = min((st.used for st in self.jobs.values()), default=0.0)
                    self.jobs[job] = JobState(used=start)
            else:
                self._forget(job, "its coordinator left")
        while (sample := done_events.try_recv()) is not None:
            try:
                _, msg = decode(payload_bytes(sample), "done")
            except ProtocolError as exc:
                self.drop(exc.reason, f"done: {exc.detail}")
                continue
            state = self.jobs.get(msg["job"])
            if keys.job_of(sample.key_expr) == msg["job"] and state is not None:
                state.wait_until = 0.0  # ask its coordinator now; its answer decides

    def _forget(self, job: str, why: str) -> None:
        state = self.jobs.pop(job, None)
        if state is not None:
            if state.publisher is not None:
                state.publisher.undeclare()
            self.log.info("dropped job %s (%s) after %d tickets", job, why, state.tickets)

    def _work_once(self, skip: str | None = None, below: float | None = None) -> bool:
        """Move every job's query along, then compute one lease (not of ``skip``; only of a
        job that has used less than ``below`` seconds, when given).

        Fair by time, not by leases: a job of 1-s tickets and one of 10-ms tickets
        alternating lease by lease would give the second 1 % of the sampler. The
        lease of the job with the least ``used`` time goes next; a job that has
        used less, whose coordinator answers and whose lease query is out is waited
        for, and the wait is counted as its time: so waiting never takes more than its
        share from the others. A job with no query out (its coordinator not yet
        listening for results), or whose last answer was "wait", is not waited for:
        jobs that never give a lease would otherwise share the sampler's time among
        themselves, doing nothing with it.
        False when no lease was computed.
        """
        now = time.monotonic()
        if self._waiting_for is not None:
            waited, since = self._waiting_for
            self._waiting_for = None
            if (state := self.jobs.get(waited)) is not None:
                state.used += now - since
        for job_id in list(self.jobs):
            state = self.jobs.get(job_id)
            if state is None or state.refused or state.busy or state.lease is not None:
                continue
            if state.asking is not None:
                if state.asking.done.is_set():
                    self._answered(job_id, state)
            elif state.wait_until <= now and self._may_ask(state, now):
                self._ask(job_id, state)
        others = [(job_id, st) for job_id, st in self.jobs.items() if job_id != skip]
        if below is not None:  # between passes of a lease: only the jobs behind it
            others = [(job_id, st) for job_id, st in others if st.used < below]
        ready = [(st.used, job_id) for job_id, st in others if st.lease is not None]
        if not ready:
            return False
        used, job_id = min(ready)
        behind = [
            (st.used, other)
            for other, st in others
            if st.lease is None
            and not st.busy
            and st.job is not None
            and _expecting(st)  # a lease query out, and its last answer was not "wait"
            and st.used < used
        ]
        if behind:
            self._waiting_for = (min(behind)[1], now)
            return False
        state = self.jobs[job_id]
        lease, state.lease = state.lease, None
        state.busy = True
        try:
            self._compute(job_id, state, lease)
        finally:
            state.busy = False
        return True

    def _may_ask(self, state: JobState, now: float) -> bool:
        if state.job is None or state.publisher is None:
            return True  # its spec first
        return state.publisher.matching_status.matching or now - state.spec_at > MATCH_SECONDS

    def _ask(self, job_id: str, state: JobState) -> None:
        """Send the job's next query, its spec or a lease request, without waiting."""
        if state.job is None:
            selector, payload, kind = keys.spec(job_id), b"", "job_spec"
        else:
            body = {"job": job_id, "worker": self.name, "sent": state.sent}
            selector, payload, kind = keys.lease(job_id), encode("lease_request", body), "lease"
        asking = state.asking = Asking(kind)

        def finished() -> None:  # on zenoh's thread, once the query is over
            asking.done.set()
            self._wake.set()

        self.session.get(
            selector,
            payload=payload,
            timeout=QUERY_TIMEOUT,
            handler=zenoh.handlers.Callback(asking.replies.append, finished),
        )

    def _answered(self, job_id: str, state: JobState) -> None:
        asking, state.asking = state.asking, None
        answer = self._first_answer(asking)  # None also for zenoh's own "timeout" reply
        state.silent = 0 if answer is not None else state.silent + 1
        if asking.kind == "job_spec":
            digest = spec_digest(asking.raw)
            if not (isinstance(answer, dict) and self._take_spec(job_id, state, answer, digest)):
                state.wait_until = time.monotonic() + _backoff(state.silent)
            return
        lease = self._check_lease(job_id, state, answer)
        now = time.monotonic()
        if lease is None:
            state.wait_until = now + _backoff(state.silent)
        elif lease["status"] == "done":
            self._forget(job_id, "the coordinator said done")
        elif lease["status"] == "wait":
            state.wait_until, state.idle = now + 0.05, True
        else:
            state.lease, state.idle = lease, False

    def _first_answer(self, asking: Asking) -> dict | str | None:
        """The decoded reply, None, or the error text of a refusal that says results are lost."""
        for reply in asking.replies:
            if reply.ok is None:
                why = payload_bytes(reply.err)[:1000].decode(errors="replace")
                if why.startswith((RESULTS_LOST, UNKNOWN_SAMPLER)):
                    return why
                self.drop("refused", f"{asking.kind}: {why[:300]}")  # logged once per 10 s
                return None
            try:
                asking.raw = payload_bytes(reply.ok)
                _, msg = decode(asking.raw, asking.kind)
                return msg
            except ProtocolError as exc:
                self.drop(exc.reason, f"{asking.kind}: {exc.detail}")
        return None

    def _take_spec(self, job_id: str, state: JobState, spec: dict, digest: str) -> bool:
        try:
            if spec["job"] != job_id:
                raise ProtocolError("job", f"spec for {spec['job']!r} under {job_id!r}")
            state.job = job_from_wire(spec, self.allow)
        except (ProtocolError, NotAllowed) as exc:
            reason = exc.detail if isinstance(exc, ProtocolError) else str(exc)
            if isinstance(exc, ProtocolError):
                self.drop(exc.reason, exc.detail)
            self._refuse(job_id, state, reason)
            return False
        except (Exception, SystemExit, GeneratorExit) as exc:  # a user's simulator: this job only
            why = f"cannot build the job: {type(exc).__name__}: {exc}"
            self._refuse(job_id, state, why, blame_job=True)
            return False
        other = mismatch(spec["code"], "sampler")
        if other is not None:  # its tickets would not be the coordinator's
            self._refuse(job_id, state, other)
            return False
        if state.job.engine == "fast" and not self._warming:  # in the background: the
            self._warming = True  # leases wait for the compile only if they come first
            threading.Thread(
                target=self._warm, args=(type(state.job.simulator),), name="warm-kernels",
                daemon=True,
            ).start()
        state.publisher = publisher(self.session, keys.results(job_id, self.name))
        state.digest = digest
        state.spec_at = time.monotonic()
        self.log.info("job %s: %s, seed %d", job_id, state.job.simulator.name, state.job.seed)
        return True

    def _refuse(self, job_id: str, state: JobState, reason: str, blame_job: bool = False) -> None:
        """Stop working on the job and tell its coordinator why (it shows the reason);
        ``blame_job``: the job's own simulator failed, as it would on any sampler."""
        self.log.error("refusing job %s: %s", job_id, reason)
        state.refused = True
        body = {"job": job_id, "worker": self.name, "reason": reason[:1000]}
        if blame_job:
            body["blame"] = "job"
        put(self.session, keys.refused(job_id, self.name), encode("refusal", body))

    def _check_lease(self, job_id: str, state: JobState, lease: dict | str | None) -> dict | None:
        if isinstance(lease, str) and lease.startswith(UNKNOWN_SAMPLER):
            now = time.monotonic()
            if state.unknown_since is None:
                state.unknown_since = now  # our token may simply not have arrived yet
            elif now - state.unknown_since > UNKNOWN_WARNING_AFTER:
                self.log.error("job %s: %s", job_id, lease)
                state.unknown_since = now  # said again after as long, not every retry
            return None
        state.unknown_since = None
        if isinstance(lease, str):  # said loudly, once: this sampler's results do not arrive
            self._refuse(job_id, state, lease)
            return None
        if lease is not None and lease["job"] != job_id:
            self.drop("job", f"lease for {lease['job']!r} under {job_id!r}")
            return None
        return lease

    def _still_wanted(self, job_id: str) -> bool:
        """Is the job still there (its token, no stop signal)?"""
        self._drain(*self._events)
        return job_id in self.jobs and not self._stop.is_set()

    def _own_seconds(self, started: float, yielded: float) -> float:
        """Time since ``started`` not spent serving other jobs (``yielded``: the total then)."""
        return time.monotonic() - started - (self._yield_seconds - yielded)

    def _between_passes(self, job_id: str, state: JobState, started: float, yielded: float) -> bool:
        """Between two passes of a lease: other jobs' leases for as long as the pass took.

        So a job with heavy tickets, or a lease made long by a slow simulator,
        shares the sampler with the others instead of holding it for the whole
        lease. The other jobs' leases do not yield in turn. Then: go on?
        """
        if not self._still_wanted(job_id):
            return False
        if not self._yielding:
            self._yielding = True
            used = state.used + self._own_seconds(started, yielded)
            began = time.monotonic()
            try:
                self._serve_others(job_id, began - self._pass_started, used)
            finally:
                self._yielding = False
                self._pass_started = time.monotonic()
                self._yield_seconds += self._pass_started - began
        return self._still_wanted(job_id)

    def _serve_others(self, job_id: str, budget: float, used: float) -> None:
        """Leases of other jobs for about ``budget`` seconds (as long as the pass took).

        The budget is the other jobs' share whether or not their coordinators are
        quick to answer: on a loaded host a lease query can take longer than a
        pass, and giving up on it would leave them one lease per pass. Waiting
        stops early when no other job has work on its way: its coordinator silent
        (a query timed out), its last answer "wait", or nothing asked. Only jobs
        that have used less than ``used`` (this job's time so far) are served: a
        lease of 1-s tickets between two 10-ms passes would take their whole turn.
        """
        deadline = time.monotonic() + budget
        while True:
            self._wake.clear()
            worked = self._work_once(skip=job_id, below=used)
            left = deadline - time.monotonic()
            if left <= 0:
                return
            if worked:
                continue
            if not any(
                _expecting(state) and state.used < used
                for other, state in self.jobs.items()
                if other != job_id
            ):
                return
            self._wake.wait(min(left, IDLE_SLEEP))

    def _compute(self, job_id: str, state: JobState, lease: dict) -> None:
        k0, k1 = lease["k0"], lease["k1"]
        started, yielded = time.monotonic(), self._yield_seconds
        if not self._yielding:
            self._pass_started = started
        try:
            res = compute_in_passes(
                state.job, k0, k1,
                keep_going=lambda: self._between_passes(job_id, state, started, yielded),
            )  # fmt: skip
        except LeaseAbandoned:
            why = "this sampler stops" if self._stop.is_set() else "the job is gone"
            self.log.info("job %s: lease [%d, %d) abandoned (%s)", job_id, k0, k1, why)
            return
        except (Exception, SystemExit, GeneratorExit) as exc:  # a simulator bug: this job only
            why = f"tickets [{k0}, {k1}) failed: {type(exc).__name__}: {exc}"
            self._refuse(job_id, state, why, blame_job=True)
            return
        finally:  # its own time: not the other jobs' leases served between its passes
            state.used += self._own_seconds(started, yielded)
        try:
            check_finite(res, k0, k1, state.job.simulator.name)
        except NonFiniteTickets as exc:
            self._refuse(job_id, state, str(exc), blame_job=True)
            return
        msg = encode(
            "result",
            {
                "job": job_id,
                "lease": lease["lease"],
                "worker": self.name,
                "k0": k0,
                "k1": k1,
                "spec": state.digest,
                "theta": res.theta,
                "utility": res.utility,
                "distance": res.distance,
                "complete": res.complete,
            },
        )
        state.publisher.put(msg)
        state.sent += 1
        state.tickets += k1 - k0
        self.log.debug("job %s: tickets [%d, %d) sent", job_id, k0, k1)


def _answers(state: JobState) -> bool:
    """Does the job's coordinator answer (its queries do not time out; not refused)?"""
    return not state.refused and state.silent == 0


def _expecting(state: JobState) -> bool:
    """Is a lease of this job on its way (a query out to a coordinator that answers)?"""
    return (
        _answers(state) and not state.idle and (state.lease is not None or state.asking is not None)
    )


def _backoff(silent: int) -> float:
    """Seconds before asking a coordinator again: 0.5 s, doubling while it stays silent."""
    return min(0.5 * 2.0 ** max(silent - 1, 0), MAX_BACKOFF)
