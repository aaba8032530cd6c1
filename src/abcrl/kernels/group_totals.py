"""Early rejection's bookkeeping with features, compiled: each ticket's summed
summaries so far, per logged policy, in one pass over the rows.

Every 16 steps the fast engine bounds each ticket's mean summaries. numpy's way
(abcrl.rollout.segment_totals on a copy of every row's 1 + F numbers) makes four
arrays of all of them at each check; with features that cost as much as the ψ sums
themselves. This pass adds the same numbers in the same order, so both give the same
bits: numpy sums a (tickets, rows, 1 + F) array over its rows one row after another
when 1 + F ≥ 2, as it always is here (tests/test_fast_engine.py compares them).
"""

from __future__ import annotations

import numpy as np

from abcrl.kernels.jit import kernel
from abcrl.policy_mix import PolicyMix


def _group_totals_loop(
    utility, feature_sums, rows, ret, sums, live, where, starts, counts, total, running
):  # fmt: skip
    """total[j, p] = Σ (utility, ψ sums) over ticket j's rows of policy p, in row order:
    a row still in the batch (``rows`` maps its place there to its row) from ``ret`` and
    ``sums``, a row dropped earlier from ``utility`` and ``feature_sums``;
    running[j, p] = how many of those rows are live. ``where`` is (n,) scratch."""
    n_groups, n_seg, width = total.shape
    g = utility.size // n_groups
    for i in range(utility.size):
        where[i] = -1
    for j in range(rows.size):
        where[rows[j]] = j
    for grp in range(n_groups):
        for s in range(n_seg):
            running[grp, s] = 0
            for f in range(width):
                total[grp, s, f] = 0.0
            for i in range(grp * g + starts[s], grp * g + starts[s] + counts[s]):
                j = where[i]
                if j >= 0:
                    running[grp, s] += live[j]
                    total[grp, s, 0] += ret[j]
                    for f in range(1, width):
                        total[grp, s, f] += sums[f - 1, j]
                else:
                    total[grp, s, 0] += utility[i]
                    for f in range(1, width):
                        total[grp, s, f] += feature_sums[i, f - 1]


_group_totals = kernel(_group_totals_loop)


class GroupTotals:
    """The scratch arrays of one simulate_fast call, reused at every check."""

    def __init__(self, n: int, n_groups: int, mix: PolicyMix, n_feat: int) -> None:
        self.where = np.empty(n, dtype=np.int64)
        self.starts = mix.starts()
        self.counts = np.asarray(mix.counts, dtype=np.int64)
        self.total = np.empty((n_groups, len(mix.counts), 1 + n_feat))
        self.running = np.empty((n_groups, len(mix.counts)), dtype=np.int64)

    def __call__(self, utility, feature_sums, rows, ret, sums, live):
        """(total, running) as abcrl.rollout.summary_totals gives them (fresh arrays; here
        also for the groups with no running row)."""
        _group_totals(
            utility, feature_sums, rows, ret, sums, live, self.where, self.starts,
            self.counts, self.total, self.running,
        )  # fmt: skip
        return self.total.copy(), self.running.copy()
