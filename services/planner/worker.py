"""The planner: a queryable that plans in the simulator it is given.

A request names a registered simulator, θ̂, the planner (LSPI, grid value
iteration or fitted Q-iteration), its settings and a seed; the reply is the
greedy policy (LSPI's basis and weights, value iteration's grid and Q table, or
FQI's tree arrays). The same request
gives the same policy: this is :func:`abcrl.planning.plan_model`.

No single request may take the planner away from others: a request that fails
is answered with an error and counted, never fatal; a plan nobody waits for
any more (its deadline passed, or its coordinator cancelled it) stops between
LSPI iterations, and a queued one is dropped unplanned. A heartbeat lets the
coordinator tell a hung planner from a busy one.
"""

from __future__ import annotations

import queue
import threading
import time

import zenoh

from abcrl import envs
from abcrl.code_id import code_id, mismatch
from abcrl.fqi import FqiSettings
from abcrl.lspi import LspiSettings, PlanCancelled
from abcrl.net import keys
from abcrl.net.codec import ProtocolError
from abcrl.net.messages import (
    PLAN_NOT_ALLOWED,
    PLAN_SIMULATOR_FAILED,
    decode,
    encode,
    policy_fields,
)
from abcrl.net.session import payload_bytes, payload_size
from abcrl.plain import from_plain
from abcrl.planning import plan_model
from abcrl.rollout import pausing
from abcrl.services.common import FairInbox, Heartbeat, Worker
from abcrl.user_errors import SimulatorError
from abcrl.value_iteration import GridSettings

#: Plan requests waiting beyond this are answered "busy" (the coordinator tries
#: the next planner); each one can take seconds.
MAX_WAITING_PLANS = 64
#: Of one client (a coordinator's name, else a job): an honest one asks one plan a job.
MAX_WAITING_PLANS_PER_CLIENT = 8


def _client(key: zenoh.KeyExpr) -> str:
    """Whose plan request: the coordinator's name its job id carries (under TLS the ACL
    makes it the requester's own), else the job id itself."""
    return keys.name_of(key).split(keys.OWNER, 1)[0]


def _busy(query: zenoh.Query) -> None:
    query.reply_err(b"busy: planner queue full")
    query.drop()


#: A request without a deadline (an older coordinator) is given this long.
DEFAULT_DEADLINE = 600.0


class Planner(Worker):
    def run(self, stop: threading.Event) -> None:
        inbox = FairInbox(
            self.drop, refuse=_busy, maxsize=MAX_WAITING_PLANS,
            per_sender=MAX_WAITING_PLANS_PER_CLIENT,
        )  # fmt: skip
        #: (job, nonce) → when a cancel saying them came (monotonic); a request of that
        #: job and nonce, queued or started before then, is abandoned. Keyed by both, so
        #: that a cancel of another nonce cannot overwrite its coordinator's.
        self._cancelled: dict[tuple[str, str], float] = {}
        self._stop = stop
        # The callbacks only hand off; planning happens on this thread.
        qa = self.session.declare_queryable(
            keys.plan_all(self.name),
            lambda q: inbox.put(
                (time.monotonic(), q), sender=_client(q.key_expr), size=payload_size(q)
            ),
        )
        cancels = self.session.declare_subscriber(keys.cancel_all(self.name), self._on_cancel)
        token = self.session.liveliness().declare_token(keys.alive("planner", self.name))
        self.log.info("planner %s ready (abcrl code %s)", self.name, code_id())
        try:
            with Heartbeat(self.session, "planner", self.name):
                while not stop.is_set():
                    try:
                        received, query = inbox.get(timeout=0.2)
                    except queue.Empty:
                        continue
                    try:
                        self._answer(query, received)
                    except (Exception, SystemExit, GeneratorExit) as exc:  # this request only
                        self.drop("failed", f"plan request: {type(exc).__name__}: {exc}")
                        query.reply_err(f"failed: {type(exc).__name__}: {exc}"[:1000].encode())
                    finally:
                        query.drop()
        finally:
            token.undeclare()
            cancels.undeclare()
            qa.undeclare()

    def _on_cancel(self, sample: zenoh.Sample) -> None:
        try:
            _, msg = decode(payload_bytes(sample), "cancel")
            if keys.name_of(sample.key_expr) != msg["job"]:
                raise ProtocolError("job", "job id in key and payload differ")
        except ProtocolError as exc:
            self.drop(exc.reason, f"cancel: {exc.detail}")
            return
        if len(self._cancelled) > 4 * MAX_WAITING_PLANS:  # bounded: only recent ones matter
            self._cancelled.pop(next(iter(self._cancelled)))
        self._cancelled[(msg["job"], msg["nonce"])] = time.monotonic()

    def _abandoned(self, job: str, received: float, deadline: float, nonce: str) -> bool:
        """Stop (or do not start) a plan: stopping, past its deadline, or cancelled since it
        came by its own coordinator (the request's nonce)."""
        at = self._cancelled.get((job, nonce), -float("inf"))
        return self._stop.is_set() or time.monotonic() > deadline or at >= received

    def _answer(self, query: zenoh.Query, received: float) -> None:
        try:
            _, req = decode(payload_bytes(query), "plan_request")
            if keys.name_of(query.key_expr) != req["job"]:
                raise ProtocolError("job", "job id in key and payload differ")
            sim = envs.make(req["simulator"], self.allow, req.get("simulator_config"))
            if req["theta"].shape != (sim.n_params,):
                raise ProtocolError(
                    "field", f"θ has {req['theta'].size} entries, {sim.name} needs {sim.n_params}"
                )
            theta = req.get("models", req["theta"])  # K models pooled, or the one
            settings = from_plain(LspiSettings, req["lspi"], "lspi")
            grid = from_plain(GridSettings, req.get("grid", {}), "grid")
            fqi = from_plain(FqiSettings, req.get("fqi", {}), "fqi")
        except ProtocolError as exc:
            self.drop(exc.reason, exc.detail)
            query.reply_err(f"refused: {exc}".encode())
            return
        except envs.SimulatorNotAllowed as exc:
            self.log.error("refusing job %s: %s", req["job"], exc)
            query.reply_err(f"{PLAN_NOT_ALLOWED} {exc}".encode())
            return
        except ValueError as exc:
            self.drop("field", str(exc))
            query.reply_err(f"refused: {exc}".encode())
            return
        job = req["job"]
        other = mismatch(req["code"], "planner")
        if other is not None:  # its plan would not be the one solve makes
            self.log.error("refusing job %s: %s", job, other)
            query.reply_err(f"{PLAN_NOT_ALLOWED} {other}".encode())
            return
        deadline = received + req.get("deadline", DEFAULT_DEADLINE)
        if self._abandoned(job, received, deadline, req["nonce"]):
            self.drop("abandoned", f"plan for job {job} no longer awaited; not started")
            query.reply_err(b"cancelled: nobody waits for this plan any more")
            return
        self.log.info("planning job=%s in %s", job, sim.name)
        t0 = time.perf_counter()

        def abandoned() -> bool:
            return self._abandoned(job, received, deadline, req["nonce"])

        def between_chunks() -> None:  # inside rollouts a slow simulator makes long
            if abandoned():
                raise PlanCancelled("plan cancelled between two chunks of rollout steps")

        try:
            with pausing(between_chunks):
                res = plan_model(
                    sim,
                    theta,
                    planner=req.get("planner", "lspi"),
                    n_rol=req["n_rol"],
                    horizon=req["horizon"],
                    seed=req["seed"],
                    lspi=settings,
                    grid=grid,
                    fqi=fqi,
                    should_stop=abandoned,
                )
        except PlanCancelled:
            self.drop(
                "abandoned", f"plan for job {job} cancelled after {time.perf_counter() - t0:.1f} s"
            )
            query.reply_err(b"cancelled: nobody waits for this plan any more")
            return
        except SimulatorError as exc:  # the simulator's code, in this model: one line
            self.log.error("job %s: %s", job, exc)
            query.reply_err(f"{PLAN_SIMULATOR_FAILED} {exc}"[:1000].encode())
            return
        except ValueError as exc:  # θ outside the valid set (InvalidTheta), work over the limits
            self.drop("field", f"plan request: {exc}")
            query.reply_err(f"refused: {exc}"[:1000].encode())
            return
        reply = encode(
            "plan_reply",
            {
                "job": req["job"],
                **policy_fields(res.policy),
                "iterations": res.iterations,
                "converged": res.converged,
            },
        )
        query.reply(query.key_expr, reply)
        self.log.info(
            "planned job=%s in %.2f s (%s, %d iterations)",
            req["job"],
            time.perf_counter() - t0,
            req.get("planner", "lspi"),
            res.iterations,
        )
