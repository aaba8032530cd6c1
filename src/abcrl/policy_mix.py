"""Several policies sharing one lockstep batch: a ticket re-simulating every logged policy.

In every group of rows (a ticket's N_trj episodes) the first ``counts[0]`` rows
follow ``policies[0]``, the next ``counts[1]`` ``policies[1]``, and so on. Each
policy reads the first ``n_uniforms`` of the mix's columns, so a row's episode
depends on its own policy and stream alone.

Acting policy by policy costs a fixed overhead per policy and step, and a log
of an online loop holds a policy per round, each acting on a few rows. So the
linear-greedy policies (alone or as the base of an ε-greedy one) that share a
basis shape are evaluated together, with each row's basis and weights gathered
per row, through the functions LinearGreedyPolicy itself uses (basis.rbf_features,
policies.linear_q and epsilon_mix): the actions are bit for bit those of the
policies one by one.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from abcrl.basis import rbf_features
from abcrl.checks import check_int
from abcrl.policies import (
    EpsilonGreedyPolicy,
    LinearGreedyPolicy,
    Policy,
    epsilon_mix,
    linear_q,
)


@dataclass(frozen=True)
class PolicyMix:
    """The logged policies as one ticket simulates them: ``counts[i]`` rows of each group
    follow ``policies[i]``, in order."""

    policies: tuple[Policy, ...]
    counts: tuple[int, ...]
    #: Evaluate the linear-greedy policies together (False: one by one; the same actions,
    #: for benchmarks/policy_mix.py to compare).
    stack: bool = True
    _plan: _Plan | None = field(default=None, init=False, repr=False, compare=False)
    _tables: list = field(default_factory=list, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.policies or len(self.policies) != len(self.counts):
            raise ValueError(
                f"a policy mix needs one row count per policy, got {len(self.policies)} "
                f"policies and {len(self.counts)} counts"
            )
        for c in self.counts:
            check_int("rows per policy", c, low=1)
        if len({p.n_actions for p in self.policies}) != 1:
            raise ValueError("the policies of a mix must have the same number of actions")
        if len(self.policies) > 1:
            object.__setattr__(self, "_plan", _Plan.of(self.policies, self.stack))

    @property
    def group_size(self) -> int:
        return sum(self.counts)

    @property
    def n_uniforms(self) -> int:
        return max(p.n_uniforms for p in self.policies)

    def segment_of_rows(self, rows: np.ndarray) -> np.ndarray:
        """The index of the policy each batch row follows."""
        return np.repeat(np.arange(len(self.counts)), self.counts)[rows % self.group_size]

    def starts(self) -> np.ndarray:
        """Where each policy's rows start inside a group."""
        return np.r_[0, np.cumsum(self.counts)[:-1]].astype(np.int64)

    def act(self, states: np.ndarray, u: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Actions for ``states`` of batch rows ``rows`` (their index decides their policy).

        The per-row tables are built once per ``rows`` array (the batch changes its rows
        only when it compacts) and reused at every step until then.
        """
        if self._plan is None:
            return self.policies[0].act(states, u[:, : self.policies[0].n_uniforms])
        if not self._tables or self._tables[0].rows is not rows:
            self._tables[:] = [_RowTables.of(self._plan, self.segment_of_rows(rows), rows)]
        t = self._tables[0]
        action = np.zeros(rows.size, dtype=np.int64)
        if t.stacked.size:
            action[t.stacked] = t.act(states[t.stacked], u[t.stacked])
        for i, idx in t.alone:
            pol = self.policies[i]
            action[idx] = pol.act(states[idx], u[idx, : pol.n_uniforms])
        return action


@dataclass(frozen=True)
class PolicyPerGroup(PolicyMix):
    """Group i of the batch follows ``policies[i]`` alone: several policies judged side by
    side, each group on its own copy of one stream (common random numbers), for the
    price of one batch (abcrl.planning judges LSPI's iterates so).

    ``counts`` holds each group's size, the same for every group; a batch has one
    group per policy.
    """

    def __post_init__(self) -> None:
        super().__post_init__()
        if len(set(self.counts)) != 1:
            raise ValueError(f"every group has the same size, got {self.counts}")

    @property
    def group_size(self) -> int:
        return self.counts[0]

    def segment_of_rows(self, rows: np.ndarray) -> np.ndarray:
        return rows // self.group_size


@dataclass
class _Plan:
    """Which policies act together (stacked linear-greedy ones) and which one by one."""

    is_stacked: np.ndarray  # (P,) bool
    stacked: np.ndarray  # indices of the stacked policies
    alone: list[int]
    k: int = 0
    inv_beta: np.ndarray | None = None  # (P, D)
    centres: np.ndarray | None = None  # (P, D, K)
    weights: np.ndarray | None = None  # (P, A, F)
    epsilon: np.ndarray | None = None  # (P,) NaN for a plain linear-greedy policy

    @classmethod
    def of(cls, policies: tuple[Policy, ...], stack: bool = True) -> _Plan:
        bases = [_linear_core(p) for p in policies]
        shapes = {(b.basis.dim, b.basis.k, b.n_actions) for b in bases if b is not None}
        if len(shapes) != 1 or not stack:  # none, or several shapes: act one by one
            none = np.zeros(len(policies), dtype=bool)
            return cls(none, np.zeros(0, np.int64), list(range(len(policies))))
        ((dim, k, n_actions),) = shapes
        is_stacked = np.array([b is not None for b in bases])
        alone = [i for i, s in enumerate(is_stacked) if not s]
        plan = cls(is_stacked, np.flatnonzero(is_stacked), alone, k)
        p, f = len(policies), 1 + k**dim
        plan.inv_beta = np.ones((p, dim))
        plan.centres, plan.weights = np.zeros((p, dim, k)), np.zeros((p, n_actions, f))
        plan.epsilon = np.full(p, np.nan)
        for i, (pol, b) in enumerate(zip(policies, bases, strict=True)):
            if b is None:
                continue
            beta = 0.5 * (b.basis.high - b.basis.low) / k
            plan.inv_beta[i] = 1.0 / beta  # as RBFBasis.features
            plan.centres[i] = b.basis.centres()
            plan.weights[i] = b.weights
            if isinstance(pol, EpsilonGreedyPolicy):
                plan.epsilon[i] = pol.epsilon
        return plan


@dataclass
class _RowTables:
    """For one batch of rows: which rows act stacked, and their policies' bases and weights
    gathered per row (contiguous columns, so a step does no gathering)."""

    rows: np.ndarray  # the batch rows these are for (compared by identity)
    stacked: np.ndarray  # positions of the stacked rows in ``rows``
    alone: list[tuple[int, np.ndarray]]  # (policy, positions of its rows)
    k: int
    centres: list[list[np.ndarray]]  # [d][i]: centre i of dimension d, per stacked row
    inv_beta: list[np.ndarray]  # [d]
    weights: list[list[np.ndarray]]  # [a][j]: weight of feature j for action a, per row
    epsilon: np.ndarray  # per stacked row; NaN: plain linear-greedy
    mixed: np.ndarray  # positions (among the stacked rows) of ε-greedy ones

    @classmethod
    def of(cls, plan: _Plan, which: np.ndarray, rows: np.ndarray) -> _RowTables:
        stacked = np.flatnonzero(plan.is_stacked[which])
        alone = [(i, np.flatnonzero(which == i)) for i in plan.alone]
        w = which[stacked]
        if not stacked.size:
            return cls(rows, stacked, alone, plan.k, [], [], [], np.zeros(0), np.zeros(0, int))
        dim = plan.centres.shape[1]
        centres = [[np.ascontiguousarray(plan.centres[w, d, i]) for i in range(plan.k)]
                   for d in range(dim)]  # fmt: skip
        inv_beta = [np.ascontiguousarray(plan.inv_beta[w, d]) for d in range(dim)]
        n_actions, n_features = plan.weights.shape[1:]
        weights = [[np.ascontiguousarray(plan.weights[w, a, j]) for j in range(n_features)]
                   for a in range(n_actions)]  # fmt: skip
        eps = plan.epsilon[w]
        return cls(rows, stacked, alone, plan.k, centres, inv_beta, weights, eps,
                   np.flatnonzero(~np.isnan(eps)))  # fmt: skip

    def act(self, states: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The stacked rows' actions: each row's own basis and weights, through the same
        functions as LinearGreedyPolicy and EpsilonGreedyPolicy."""
        feats = rbf_features(states, self.centres, self.inv_beta, self.k)
        action = np.argmax(linear_q(feats, self.weights), axis=1)
        m = self.mixed
        if m.size:
            n_actions = len(self.weights)
            action[m] = epsilon_mix(action[m], u[m], self.epsilon[m], n_actions)
        return action


def _linear_core(policy: Policy) -> LinearGreedyPolicy | None:
    """The linear-greedy policy a stacked evaluation can stand in for, or None."""
    if isinstance(policy, LinearGreedyPolicy):
        return policy
    if isinstance(policy, EpsilonGreedyPolicy) and isinstance(policy.base, LinearGreedyPolicy):
        return policy.base
    return None
