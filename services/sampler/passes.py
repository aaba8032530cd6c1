"""A lease computed in passes: bounded memory, and a point between passes to leave or yield.

The results do not depend on how a lease is split (tickets are pure), so the
passes are sized freely: by episodes, feature cells, simulated steps and time.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from abcrl.limits import MAX_FEATURE_CELLS, MAX_PASS_STEPS, MAX_ROWS_PER_PASS
from abcrl.rollout import pausing
from abcrl.services.pacing import next_batch
from abcrl.tickets import TicketJob, TicketResults, compute_tickets, prior_step_cost
from abcrl.user_errors import Abandoned

#: How long one pass of a lease aims to take: between passes, the other jobs get
#: their turn, so no job holds a sampler longer than about this (or one ticket).
PASS_SECONDS = 0.3


class LeaseAbandoned(Abandoned):
    """``keep_going`` said no between two passes, or inside one: nobody wants this
    lease's results (its job is gone, or the sampler is stopping)."""


def compute_in_passes(
    job: TicketJob,
    k0: int,
    k1: int,
    max_rows: int = MAX_ROWS_PER_PASS,
    keep_going: Callable[[], bool] | None = None,
    pass_seconds: float = PASS_SECONDS,
) -> TicketResults:
    """A lease's tickets in passes of at most ``max_rows`` episodes (bounded memory).

    With the features statistic each episode carries 1 + k^D sums, so passes
    are also held to MAX_FEATURE_CELLS episode × feature cells, and to about
    MAX_PASS_STEPS simulated steps (substeps included). Passes also aim at
    ``pass_seconds`` each: the first is one ticket, the next are sized from the
    pace (abcrl.services.pacing). Between passes ``keep_going`` is asked, which is where a sampler
    leaves a job that is gone and gives other jobs their turn; and inside a pass every
    ``pass_seconds`` of it (abcrl.rollout.pausing), for a pass of one ticket that a
    slow simulator makes last far longer. The results do not depend on the split
    (tickets are pure), nor on the pauses.
    """
    if job.features is not None:
        max_rows = min(max_rows, MAX_FEATURE_CELLS // (1 + job.features.basis.n_features))
    cost = prior_step_cost(job.simulator, job.prior)
    most = max(
        1, min(max_rows // job.n_trj, int(MAX_PASS_STEPS // (job.n_trj * job.horizon * cost)))
    )
    parts, a, size, last_pace = [], k0, 1, None
    checked = paused = 0.0  # per pass: when keep_going was last asked, and how long it took

    def inside() -> None:  # between two chunks of steps of a pass
        nonlocal checked, paused
        now = time.perf_counter()
        if keep_going is None or now - checked < pass_seconds:
            return
        go = keep_going()
        checked = time.perf_counter()
        paused += checked - now  # other jobs' time: not this pass's pace
        if not go:
            raise LeaseAbandoned(f"[{k0}, {k1}) abandoned inside tickets from {a}")

    while a < k1:
        if parts and keep_going is not None and not keep_going():
            raise LeaseAbandoned(f"[{k0}, {k1}) abandoned at ticket {a}")
        b = min(a + size, k1)
        checked = started = time.perf_counter()
        paused = 0.0
        with pausing(inside):
            parts.append(compute_tickets(job, a, b))
        elapsed = time.perf_counter() - started - paused
        size, last_pace = next_batch(b - a, elapsed, last_pace, pass_seconds), elapsed / (b - a)
        size = int(np.clip(size, 1, most))
        a = b
    return parts[0] if len(parts) == 1 else TicketResults.concat(parts)
