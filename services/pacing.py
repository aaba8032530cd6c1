"""How many tickets the next batch holds: a coordinator's lease, a sampler's pass.

Both aim at a target time per batch, so that a job holds a sampler only briefly
and a lease that dies loses little. Past the target a batch keeps doubling for
as long as that makes each ticket markedly cheaper: tickets whose steps cost
more in fixed per-step overhead than in rows (a log of many policies, each
acting on a few rows) would otherwise be computed one at a time, tens of times
slower than in bulk.
"""

from __future__ import annotations

#: A batch may take up to this many times its target while doubling still pays.
STRETCH = 4.0
#: Doubling pays while a ticket gets at least this much cheaper (pace ratio).
GAIN = 0.75


def next_batch(n: int, elapsed: float, last_pace: float | None, target: float) -> int:
    """The next batch's size after ``n`` tickets took ``elapsed`` s (the batch before them:
    ``last_pace`` s a ticket, None if none)."""
    pace = max(elapsed / n, 1e-9)
    if elapsed < target:
        return max(int(target / pace), 2 * n)
    if elapsed > STRETCH * target:
        return max(1, int(STRETCH * target / pace))
    if last_pace is None or pace < GAIN * last_pace:
        return 2 * n
    return n
