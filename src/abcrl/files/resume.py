"""Whether a journaled job can be resumed faithfully by this abcrl: before any lease."""

from __future__ import annotations

import hashlib

import numpy as np

from abcrl.files.journal import JournaledJob, JournalError
from abcrl.tickets import TicketJob, compute_tickets

#: Journaled tickets a resumed job recomputes before trusting the rest: this many drawn
#: at random, and at least as many of the lowest distances.
RECHECKED_TICKETS = 8
#: At most this many of the lowest are recomputed, however many models the job keeps.
MAX_RECHECKED_LOWEST = 256


def check_resumable(
    jj: JournaledJob, job: TicketJob, spec: bytes, limit: int, keeps: int = 1
) -> None:
    """Refuse (JournalError, one line) a journaled job this abcrl would not finish faithfully.

    The job spec must be the one rebuilt from the journaled settings (another
    version computes other tickets), every ticket must lie in 0 … ``limit``−1,
    and tickets, recomputed, must match bit for bit: the ``keeps`` (the models
    the job keeps: --accept, ABC-SMC's population; at least
    :data:`RECHECKED_TICKETS` // 2, at most :data:`MAX_RECHECKED_LOWEST`) whose
    distance is lowest against their round's ε, and as many others as that
    lower bound, drawn from a stream seeded by the job id. So a row edited,
    checksum and all, to join the models kept is caught; the checksums catch
    damage, not an editor who recomputes them (the journal is the user's own
    file, not a boundary of trust).
    """
    res = jj.results
    if spec != jj.spec:
        raise JournalError(
            f"job {jj.id}: the journaled job spec differs from the one this abcrl rebuilds from "
            "its settings: the simulator's code, its data or its prior changed since it was "
            "journaled; it cannot be resumed"
        )
    if len(res) == 0:
        return
    out = (res.ticket < 0) | (res.ticket >= limit)
    if out.any():
        raise JournalError(
            f"job {jj.id}: journaled ticket {int(res.ticket[out][0])} is outside the job's "
            f"0 … {limit - 1}; it cannot be resumed"
        )
    ratio = (
        res.distance / job.early_rejection.threshold(res.ticket)
        if (job.early_rejection is not None)
        else res.distance
    )
    order = np.argsort(ratio, kind="stable")
    half = RECHECKED_TICKETS // 2
    picked = list(order[: max(half, min(keeps, MAX_RECHECKED_LOWEST))])
    rest = np.setdiff1d(np.arange(len(res)), picked)
    seed = int.from_bytes(hashlib.sha256(jj.id.encode()).digest()[:8], "little")
    rng = np.random.default_rng(seed)
    picked += list(rng.choice(rest, size=min(half, rest.size), replace=False))
    for i in sorted(picked):
        k = int(res.ticket[i])
        fresh = compute_tickets(job, k, k + 1)
        same = (
            fresh.theta[0].tobytes() == np.asarray(res.theta[i], "<f8").tobytes()
            and np.float64(fresh.utility[0]).tobytes() == np.float64(res.utility[i]).tobytes()
            and np.float64(fresh.distance[0]).tobytes() == np.float64(res.distance[i]).tobytes()
            and bool(fresh.complete[0]) == bool(res.complete[i])
        )
        if not same:
            raise JournalError(
                f"job {jj.id}: journaled ticket {k} differs from its recomputation (d = "
                f"{float(res.distance[i])!r} journaled, {float(fresh.distance[0])!r} computed): "
                "the simulator's code changed since it was journaled (abcrl's own is checked "
                "before), or the journal was edited; it cannot be resumed"
            )
