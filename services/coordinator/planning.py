"""A job's planning step on the cluster: ask live planners in turn until one answers.

A planner that fails, dies, hangs or outlives ``plan_timeout`` is not asked
again for this job (unless it leaves and comes back); with none left to ask
the job waits up to its timeout for one, then raises JobTimeout. Meanwhile the
job keeps handling membership and heartbeats (``job._pump``), and a request
given up for any reason is cancelled on the planner so that it stops computing.
"""

from __future__ import annotations

import queue
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import zenoh

from abcrl import envs
from abcrl.code_id import code_id
from abcrl.files.datafile import check_policy
from abcrl.fqi import FqiSettings
from abcrl.lspi import LspiSettings
from abcrl.net import keys
from abcrl.net.codec import ProtocolError
from abcrl.net.messages import PLAN_NOT_ALLOWED, PLAN_SIMULATOR_FAILED, decode, encode, policy_of
from abcrl.net.session import payload_bytes, put
from abcrl.plain import to_plain
from abcrl.planning import Planned
from abcrl.policies import Policy
from abcrl.services.coordinator.errors import JobCancelled, JobRefused
from abcrl.services.coordinator.members import WorkerWait
from abcrl.value_iteration import GridSettings

if TYPE_CHECKING:
    from abcrl.services.coordinator.job import ClusterJob

#: How long to leave a planner that said "busy" before asking it again.
BUSY_RETRY = 1.0


@dataclass
class PlanReply:
    """A planner's answer (an abcrl.planning.Planned)."""

    policy: Policy
    iterations: int
    converged: bool


def plan_request(
    job: ClusterJob,
    theta: np.ndarray,
    *,
    planner: str,
    n_rol: int,
    horizon: int,
    seed: int,
    lspi: LspiSettings,
    grid: GridSettings,
    fqi: FqiSettings,
    plan_timeout: float,
) -> bytes:
    """The request for abcrl.planning.plan_model's plan with these keywords; θ ``(K, P)``
    asks for the K models pooled (``models``; ``theta`` is the first)."""
    models = np.atleast_2d(np.asarray(theta, dtype=np.float64))
    body = {
        "job": job.job_id,
        "simulator": envs.spec_of(job.job.simulator),
        "theta": models[0],
        "planner": planner,
        "n_rol": n_rol,
        "horizon": horizon,
        "seed": seed,
        "lspi": to_plain(lspi),
        "grid": to_plain(grid),
        "fqi": to_plain(fqi),
        "deadline": min(float(plan_timeout), 86_400.0),
        "code": code_id(),  # a planner running other code refuses the plan
        "nonce": job.plan_nonce,  # its cancels say it too
    }
    if models.shape[0] > 1:
        body["models"] = models
    config = envs.config_of(job.job.simulator)
    if config is not None:
        body["simulator_config"] = config
    return encode("plan_request", body)


def plan(job: ClusterJob, request: bytes, plan_timeout: float) -> Planned:
    """The plan :func:`plan_request` asks for, from the first live planner that answers."""
    members = job.members
    #: planner → why it will not be asked again for this job (failed, timed out, gone)
    failed: dict[str, str] = {}
    lost_at: dict[str, float] = {}  # of those: hung, gone or no answer, and since when
    busy_until: dict[str, float] = {}
    wait = WorkerWait("no planner available", job.timeout, job.log)
    wait.none(time.monotonic(), str)  # the clock runs until a planner works on this plan

    def give_up() -> str:
        why = "; ".join(f"{n}: {r}" for n, r in sorted(failed.items()))
        return f"no planner answered job {job.job_id} for {job.timeout:g} s" + (
            f" ({why})" if why else " (none alive)"
        )

    while True:
        now = job._pump(0.0)
        if job._cancelled.is_set():
            raise JobCancelled(f"job {job.job_id} cancelled")
        for name in list(failed):  # a planner that left and came back is asked again
            if name not in members.planners:
                del failed[name]
        for name in list(lost_at):  # as is one that hung, or was cut off, and beats again
            if name not in failed:
                del lost_at[name]
            elif members.beating_since(name, lost_at[name]):
                job.log.warning("planner %s beats again: asking it again", name)
                del failed[name], lost_at[name]
        live = members.planners - members.silent
        if live and live <= set(job.refused):
            reasons = "; ".join(f"{n}: {job.refused[n]}" for n in sorted(live))
            raise JobRefused(
                f"every planner refused job {job.job_id}: {reasons}",
                job_fault=bool(job.job_faults & live),
            )
        candidates = sorted(
            n
            for n in live - set(failed) - set(job.refused)
            if busy_until.get(n, 0.0) <= now and ("planner", n) not in members.leaving
        )
        if not candidates:
            wait.none(now, give_up)
            job._pump(0.1)
            continue
        name = candidates[0]
        outcome = _ask(job, name, request, plan_timeout)
        if isinstance(outcome, PlanReply):
            return outcome
        kind, why = outcome
        if kind == "busy":
            busy_until[name] = time.monotonic() + BUSY_RETRY
        else:
            failed[name] = why
            if kind == "lost":  # hung, gone or cut off: asked again once it beats again
                lost_at[name] = time.monotonic()
            wait.found()  # its time to answer was not time without a planner
            wait.none(time.monotonic(), give_up)


def _ask(job: ClusterJob, name: str, request: bytes, plan_timeout: float):
    """One request to one planner: its plan (a PlanReply), or (``busy``|``failed``|``lost``,
    why); ``lost``: it hung, went or gave no answer, and may be asked again once it beats."""
    job.log.info("asking planner %s", name)
    replies: queue.SimpleQueue = queue.SimpleQueue()
    job.session.get(
        keys.plan(name, job.job_id),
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
        now = job._pump(0.0)
        if reply is False:
            why = _why_give_up(job, name, now > deadline, plan_timeout)
            if why is None:
                continue
            _cancel(job, name)
            job.log.warning("planner %s given up: %s", name, why)
            return ("lost" if why != "cancelled" else "failed", why)
        if reply is None:
            why = f"no answer within --plan-timeout {plan_timeout:g} s (died?)"
            _cancel(job, name)
            job.log.warning("planner %s gave no answer (died or timed out)", name)
            return ("lost", why)
        if reply.ok is None:
            why = payload_bytes(reply.err)[:1000].decode(errors="replace")
            for never in (PLAN_NOT_ALLOWED, PLAN_SIMULATOR_FAILED):  # do not ask it again
                if why.startswith(never):
                    job.refused[name] = why[len(never) :].strip()
                    if never == PLAN_SIMULATOR_FAILED:
                        job.job_faults.add(name)
                    job.log.info("planner %s refused: %s", name, why[:200])  # said at the end
                    return ("failed", why)
            if why.startswith("busy"):
                return ("busy", why)
            job.log.warning("planner %s: %s", name, why[:200])  # why: "failed: …" and such
            return ("failed", why)
        try:
            _, msg = decode(payload_bytes(reply.ok), "plan_reply")
            if msg["job"] != job.job_id:
                raise ProtocolError("job", f"plan for {msg['job']!r}")
            policy = policy_of(msg)
            try:  # a planner's policy for another simulator would be evaluated as this one's
                check_policy(policy, job.job.simulator)
            except ValueError as exc:
                raise ProtocolError("field", f"the planned policy {exc}") from None
        except (ProtocolError, ValueError) as exc:
            job.drop(getattr(exc, "reason", "field"), f"plan reply: {exc}")
            continue
        return PlanReply(policy, msg["iterations"], msg["converged"])


def _why_give_up(job: ClusterJob, name: str, late: bool, plan_timeout: float) -> str | None:
    """Why to stop waiting for planner ``name`` now, or None to go on waiting."""
    if name not in job.members.planners or ("planner", name) in job.members.leaving:
        return "gone"
    if name in job.members.silent:
        return "silent (hung?)"
    if late:
        return f"no answer within --plan-timeout {plan_timeout:g} s"
    if job._cancelled.is_set():
        return "cancelled"
    return None


def _cancel(job: ClusterJob, name: str) -> None:
    """Tell a planner nobody waits for this job's plan (it stops between LSPI iterations)."""
    body = {"job": job.job_id, "nonce": job.plan_nonce}
    put(job.session, keys.cancel(name, job.job_id), encode("cancel", body))
