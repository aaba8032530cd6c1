"""The planner: a queryable that plans with LSPI in the simulator it is given.

A request names a registered simulator, θ̂, the rollout and LSPI settings and a
seed; the reply is the greedy policy (basis spec + weights). The same request
gives the same policy: this is :func:`abcrl.solve.plan`.
"""

from __future__ import annotations

import queue
import threading
import time

import numpy as np
import zenoh
from abcrl.services.common import Inbox, Worker

from abcrl import envs
from abcrl.lspi import LspiSettings
from abcrl.net import keys
from abcrl.net.codec import ProtocolError
from abcrl.net.messages import PLAN_NOT_ALLOWED, decode, encode
from abcrl.net.session import payload_bytes
from abcrl.solve import plan

#: Plan requests waiting beyond this are answered "busy" (the coordinator tries
#: the next planner); each one can take seconds.
MAX_WAITING_PLANS = 64


def _busy(query: zenoh.Query) -> None:
    query.reply_err(b"busy: planner queue full")
    query.drop()


class Planner(Worker):
    def run(self, stop: threading.Event) -> None:
        inbox = Inbox(self.drop, refuse=_busy, maxsize=MAX_WAITING_PLANS)
        # The callback only hands the query off; planning happens on this thread.
        qa = self.session.declare_queryable(keys.plan_all(self.name), inbox.put)
        token = self.session.liveliness().declare_token(keys.alive("planner", self.name))
        self.log.info("planner %s ready", self.name)
        try:
            while not stop.is_set():
                try:
                    query = inbox.get(timeout=0.2)
                except queue.Empty:
                    continue
                try:
                    self._answer(query)
                finally:
                    query.drop()
        finally:
            token.undeclare()
            qa.undeclare()

    def _answer(self, query: zenoh.Query) -> None:
        try:
            _, req = decode(payload_bytes(query), "plan_request")
            if keys.name_of(query.key_expr) != req["job"]:
                raise ProtocolError("job", "job id in key and payload differ")
            sim = envs.make(req["simulator"], self.allow, req.get("simulator_config"))
            if req["theta"].shape != (sim.n_params,):
                raise ProtocolError(
                    "field", f"θ has {req['theta'].size} entries, {sim.name} needs {sim.n_params}"
                )
            settings = LspiSettings(**req["lspi"])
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
        self.log.info("planning job=%s in %s", req["job"], sim.name)
        t0 = time.perf_counter()
        res = plan(
            sim,
            req["theta"],
            n_rol=req["n_rol"],
            horizon=req["horizon"],
            seed=req["seed"],
            settings=settings,
        )
        pol = res.policy
        reply = encode(
            "plan_reply",
            {
                "job": req["job"],
                "basis": pol.basis.to_dict(),
                "weights": np.asarray(pol.weights),
                "iterations": res.iterations,
                "converged": res.converged,
            },
        )
        query.reply(query.key_expr, reply)
        self.log.info(
            "planned job=%s in %.2f s (%d LSPI iterations)",
            req["job"],
            time.perf_counter() - t0,
            res.iterations,
        )
