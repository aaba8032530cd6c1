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
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zenoh
from abcrl.services.common import Heartbeat, Worker

from abcrl import envs
from abcrl.limits import MAX_FEATURE_CELLS, MAX_PASS_STEPS, MAX_ROWS_PER_PASS
from abcrl.net import keys
from abcrl.net.codec import ProtocolError
from abcrl.net.jobspec import job_from_wire
from abcrl.net.messages import RESULTS_LOST, UNKNOWN_SAMPLER, decode, encode
from abcrl.net.session import payload_bytes, publisher, put
from abcrl.tickets import TicketJob, TicketResults, compute_tickets, prior_step_cost

QUERY_TIMEOUT = 5.0
#: How long the coordinator may not know our token before that is worth an error line.
UNKNOWN_WARNING_AFTER = 3.0
IDLE_SLEEP = 0.02


@dataclass
class JobState:
    job: TicketJob | None = None
    refused: bool = False
    publisher: zenoh.Publisher | None = None
    wait_until: float = 0.0
    tickets: int = 0
    #: Since when its coordinator says it knows no token of ours (None: it does).
    unknown_since: float | None = None


class Sampler(Worker):
    def __init__(
        self,
        session: zenoh.Session,
        name: str,
        log: logging.Logger,
        allow: envs.Allow = envs.BUILT_INS,
    ) -> None:
        super().__init__(session, name, log, allow)
        self.jobs: dict[str, JobState] = {}

    def run(self, stop: threading.Event) -> None:
        s = self.session
        token = s.liveliness().declare_token(keys.alive("sampler", self.name))
        job_events = s.liveliness().declare_subscriber(keys.alive_all("job"), history=True)
        done_events = s.declare_subscriber(keys.DONE_ALL)
        self._events = (job_events, done_events)
        self._stop = stop
        self.log.info("sampler %s ready", self.name)
        try:
            with Heartbeat(s, "sampler", self.name):
                while not stop.is_set():
                    self._drain(job_events, done_events)
                    if not self._work_once():
                        time.sleep(IDLE_SLEEP)
        finally:
            for state in self.jobs.values():
                if state.publisher is not None:
                    state.publisher.undeclare()
            done_events.undeclare()
            job_events.undeclare()
            token.undeclare()

    def _drain(self, job_events, done_events) -> None:
        while (sample := job_events.try_recv()) is not None:
            job = keys.name_of(sample.key_expr)
            if sample.kind == zenoh.SampleKind.PUT:
                if job not in self.jobs:
                    self.log.info("job %s announced", job)
                    self.jobs[job] = JobState()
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

    def _work_once(self) -> bool:
        """One lease of one job; False when there was nothing to do."""
        now = time.monotonic()
        for job_id in list(self.jobs):
            state = self.jobs.get(job_id)
            if state is None or state.refused or state.wait_until > now:
                continue
            # Round-robin: move this job to the back.
            self.jobs[job_id] = self.jobs.pop(job_id)
            if state.job is None and not self._fetch_spec(job_id, state):
                continue
            lease = self._lease(job_id)
            if lease is None:
                state.wait_until = now + 0.5
                continue
            if lease["status"] == "done":
                self._forget(job_id, "the coordinator said done")
                continue
            if lease["status"] == "wait":
                state.wait_until = now + 0.05
                continue
            self._compute(job_id, state, lease)
            return True
        return False

    def _reply(self, selector: str, payload: bytes, kind: str) -> dict | str | None:
        """The decoded reply, None, or the error text of a refusal that says results are lost."""
        for reply in self.session.get(selector, payload=payload, timeout=QUERY_TIMEOUT):
            if reply.ok is None:
                why = payload_bytes(reply.err)[:1000].decode(errors="replace")
                if why.startswith((RESULTS_LOST, UNKNOWN_SAMPLER)):
                    return why
                self.drop("refused", f"{selector}: {why[:300]}")  # logged once per 10 s
                return None
            try:
                _, msg = decode(payload_bytes(reply.ok), kind)
                return msg
            except ProtocolError as exc:
                self.drop(exc.reason, f"{kind}: {exc.detail}")
        return None

    def _fetch_spec(self, job_id: str, state: JobState) -> bool:
        spec = self._reply(keys.spec(job_id), b"", "job_spec")
        if not isinstance(spec, dict):
            state.wait_until = time.monotonic() + 0.5
            return False
        try:
            if spec["job"] != job_id:
                raise ProtocolError("job", f"spec for {spec['job']!r} under {job_id!r}")
            state.job = job_from_wire(spec, self.allow)
        except (ProtocolError, envs.SimulatorNotAllowed) as exc:
            reason = exc.detail if isinstance(exc, ProtocolError) else str(exc)
            if isinstance(exc, ProtocolError):
                self.drop(exc.reason, exc.detail)
            self._refuse(job_id, state, reason)
            return False
        except Exception as exc:  # a user's simulator that fails to build: this job only
            self._refuse(job_id, state, f"cannot build the job: {type(exc).__name__}: {exc}")
            return False
        state.publisher = publisher(self.session, keys.results(job_id, self.name))
        _wait_for_subscriber(state.publisher)
        self.log.info("job %s: %s, seed %d", job_id, state.job.simulator.name, state.job.seed)
        return True

    def _refuse(self, job_id: str, state: JobState, reason: str) -> None:
        """Stop working on the job and tell its coordinator why (it shows the reason)."""
        self.log.error("refusing job %s: %s", job_id, reason)
        state.refused = True
        body = {"job": job_id, "worker": self.name, "reason": reason[:1000]}
        put(self.session, keys.refused(job_id, self.name), encode("refusal", body))

    def _lease(self, job_id: str) -> dict | None:
        request = encode("lease_request", {"job": job_id, "worker": self.name})
        lease = self._reply(keys.lease(job_id), request, "lease")
        state = self.jobs[job_id]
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
        """Between passes: is the job still there (its token, no stop signal)?"""
        self._drain(*self._events)
        return job_id in self.jobs and not self._stop.is_set()

    def _compute(self, job_id: str, state: JobState, lease: dict) -> None:
        k0, k1 = lease["k0"], lease["k1"]
        try:
            res = compute_in_passes(
                state.job, k0, k1, keep_going=lambda: self._still_wanted(job_id)
            )
        except LeaseAbandoned:
            self.log.info("job %s: lease [%d, %d) abandoned (the job is gone)", job_id, k0, k1)
            return
        except Exception as exc:  # θ outside the valid set, a simulator's bug: this job only
            self._refuse(job_id, state, f"tickets [{k0}, {k1}) failed: {type(exc).__name__}: {exc}")
            return
        if not (np.all(np.isfinite(res.distance)) and np.all(np.isfinite(res.utility))):
            self._refuse(job_id, state, f"tickets [{k0}, {k1}) gave non-finite distances")
            return
        msg = encode(
            "result",
            {
                "job": job_id,
                "lease": lease["lease"],
                "worker": self.name,
                "k0": k0,
                "k1": k1,
                "theta": res.theta,
                "utility": res.utility,
                "distance": res.distance,
                "complete": res.complete,
            },
        )
        state.publisher.put(msg)
        state.tickets += k1 - k0
        self.log.debug("job %s: tickets [%d, %d) sent", job_id, k0, k1)


class LeaseAbandoned(RuntimeError):
    """``keep_going`` said no between two passes: nobody wants this lease's results."""


def compute_in_passes(
    job: TicketJob,
    k0: int,
    k1: int,
    max_rows: int = MAX_ROWS_PER_PASS,
    keep_going: Callable[[], bool] | None = None,
) -> TicketResults:
    """A lease's tickets in passes of at most ``max_rows`` episodes (bounded memory).

    With the features statistic each episode carries 1 + k^D sums, so passes
    are also held to MAX_FEATURE_CELLS episode × feature cells. A pass is also
    held to about MAX_PASS_STEPS simulated steps (substeps included), so that
    ``keep_going`` is asked often enough for a sampler to leave a job that is gone.
    """
    if job.features is not None:
        max_rows = min(max_rows, MAX_FEATURE_CELLS // job.features.data.size)
    cost = prior_step_cost(job.simulator, job.prior)
    per_pass = max(
        1, min(max_rows // job.n_trj, int(MAX_PASS_STEPS // (job.n_trj * job.horizon * cost)))
    )
    if k1 - k0 <= per_pass:
        return compute_tickets(job, k0, k1)
    parts = []
    for a in range(k0, k1, per_pass):
        if parts and keep_going is not None and not keep_going():
            raise LeaseAbandoned(f"[{k0}, {k1}) abandoned at ticket {a}")
        parts.append(compute_tickets(job, a, min(a + per_pass, k1)))
    return TicketResults.concat(parts)


def _wait_for_subscriber(pub: zenoh.Publisher, timeout: float = 2.0) -> None:
    """The first put after declaring can be missed until routes are known (DESIGN §4)."""
    deadline = time.monotonic() + timeout
    while not pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.01)
