"""Distances between observed and simulated utilities (docs/algorithm.md#statistics).

``hoeffding`` is the paper's eq. 3.1: |Û_dat − Û_k| minus a Hoeffding bound, a
lower bound on the true utility gap with probability ≥ 1 − δ. A log of several
policies is compared policy by policy: each logged policy's episodes against
the same policy simulated in the model, never the mixture as one. ``utility`` drops
the bound term. With the paper's U_range the bound (≈ 11.7 at N_dat = N_trj = 100)
exceeds the pendulum prior's whole spread of values, so ``hoeffding`` accepts
the first draw there; ``utility`` grows more selective with data. Reports must
say which one was used.

``features`` goes beyond the paper (its proposed future work; docs/algorithm.md#features): each
episode is summarised by its utility and its discounted feature expectation
(1 − γ) Σ_t γ^t ψ(s_t) over the planner's RBF basis, and the distance is the
Euclidean norm of the weighted differences of the means, each logged policy's
means side by side (a policy's block weighted by the square root of its share
of the log, so that the squares average over episodes and ε keeps its scale
as a log gains policies). The weights are one
over each coordinate's spread across a pilot sample of prior draws, so that
every coordinate counts in units of how much the prior moves it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from abcrl.basis import RBFBasis
from abcrl.checks import check_int
from abcrl.limits import MAX_FEATURES, MAX_SUMMARY

#: Bound on summary means and weights: far beyond any real one, and it keeps
#: every distance finite.
_LARGE = 1e100

STATISTICS = ("hoeffding", "utility", "features", "ends")
#: The statistics that compare episode summaries (FeatureSummary), not utilities alone.
SUMMARY_STATISTICS = ("features", "ends")


def hoeffding_bound(n_dat: int, n_trj: int, delta: float, u_range: float) -> float:
    """U_range · sqrt(ln(2/δ)(N_dat + N_trj) / (2 N_dat N_trj))."""
    if n_dat < 1 or n_trj < 1:
        raise ValueError(f"n_dat and n_trj must be ≥ 1, got {n_dat} and {n_trj}")
    if not 0.0 < delta < 1.0:
        raise ValueError(f"delta must be in (0, 1), got {delta!r}")
    if not (math.isfinite(u_range) and u_range >= 0):
        raise ValueError(f"u_range must be a finite number ≥ 0, got {u_range!r}")
    return u_range * math.sqrt(math.log(2.0 / delta) * (n_dat + n_trj) / (2.0 * n_dat * n_trj))


@dataclass(frozen=True)
class UtilityStatistic:
    """The utility statistics' distance, policy by policy.

    For each logged policy i, d_i = |Û_dat,i − Û_k,i| − bound_i, where bound_i is
    ``hoeffding``'s term for that policy's N_dat,i observed and N_trj,i simulated
    episodes (0 for ``utility``); a ticket's distance is the largest d_i, so a
    model is accepted only when every logged policy's utility matches. With one
    logged policy this is the paper's eq. 3.1.
    """

    name: str
    delta: float
    u_range: float

    def __post_init__(self) -> None:
        if self.name not in STATISTICS:
            raise ValueError(f"unknown statistic {self.name!r}; allowed: {', '.join(STATISTICS)}")
        hoeffding_bound(1, 1, self.delta, self.u_range)  # validates the inputs

    def bound(self, n_dat: int, n_trj: int) -> float:
        """The term subtracted for N_dat observed and N_trj simulated episodes of one policy."""
        if self.name != "hoeffding":
            return 0.0
        return hoeffding_bound(n_dat, n_trj, self.delta, self.u_range)

    def distance(self, data: np.ndarray, simulated: np.ndarray, bounds: np.ndarray) -> np.ndarray:
        """max_i |data_i − simulated_ki| − bounds_i for rows k of ``simulated`` (n, policies)."""
        sim = np.asarray(simulated, dtype=np.float64)
        return np.max(np.abs(np.asarray(data) - sim) - np.asarray(bounds), axis=-1)

    def to_dict(self) -> dict:
        return {"name": self.name, "delta": self.delta, "u_range": self.u_range}


def feature_expectations(
    transitions, n_episodes: int, basis: RBFBasis, gamma: float, stride: int = 1
) -> np.ndarray:
    """Per episode, (1 − γ) Σ_t γ^t ψ(s_t), from transitions recorded in step order; with
    ``stride`` m, (1 − γ^m) Σ_{t = 0, m, 2m, …} γ^t ψ(s_t) (the same for m = 1)."""
    return feature_expectations_at(transitions, n_episodes, basis, gamma, (stride,))[0]


def feature_expectations_at(
    transitions, n_episodes: int, basis: RBFBasis, gamma: float, strides: tuple[int, ...]
) -> list[np.ndarray]:
    """:func:`feature_expectations` for each of ``strides``, the features made once.

    Summed in step order, in pieces of FEATURE_ROWS rows, the steps of weight 0 left out:
    the same sums as in one piece (np.add.at adds row by row), without the features of a
    whole log at once (50 MB for the 360,000 states of Fig. 3's N_dat 1000).
    """
    order = np.argsort(transitions.episode, kind="stable")
    ep = transitions.episode[order]
    starts = np.r_[0, np.flatnonzero(np.diff(ep)) + 1] if ep.size else np.zeros(0, np.int64)
    t = np.arange(ep.size) - np.repeat(starts, np.diff(np.r_[starts, ep.size]))
    out = [np.zeros((n_episodes, basis.n_features)) for _ in strides]
    for lo in range(0, ep.size, FEATURE_ROWS):
        part = slice(lo, lo + FEATURE_ROWS)
        psi = basis.features(transitions.state[order[part]])
        discounts = gamma ** t[part]
        for sums, stride in zip(out, strides, strict=True):
            weights = psi_weights(discounts, t[part], stride, gamma)
            used = np.flatnonzero(weights)  # adding a 0 (to a sum ≥ +0) changes no bit
            np.add.at(sums, ep[part][used], psi[used] * weights[used, None])
    return out


def psi_weights(discounts, steps, stride: int, gamma: float):
    """ψ's weight at ``steps`` (arrays or one int) whose discounts γ^t are ``discounts``:
    (1 − γ^m) γ^t at every m-th step, 0 between ((1 − γ) γ^t for m = 1). The one
    definition the data's sums, both engines and early rejection's bound share."""
    return (1.0 - gamma**stride) * discounts * (steps % stride == 0)


#: Rows whose features :func:`feature_expectations` makes at once.
FEATURE_ROWS = 1 << 15
#: The most steps between two ψ of the features statistic (its ``feature_stride``).
MAX_FEATURE_STRIDE = 1000


def end_states(transitions, n_episodes: int, state_dim: int) -> np.ndarray:
    """Per episode, the state its last recorded transition led to (zeros for none)."""
    out = np.zeros((n_episodes, state_dim))
    order = np.argsort(transitions.episode, kind="stable")  # step order within an episode
    ep = transitions.episode[order]
    if ep.size:
        last = np.r_[np.flatnonzero(np.diff(ep)), ep.size - 1]
        out[ep[last]] = transitions.next_state[order][last]
    return out


@dataclass(frozen=True)
class FeatureSummary:
    """What ``features`` and ``ends`` compare: observed means and each coordinate's weight.

    Coordinates are, for each logged policy in turn, [utility, ψ_1 … ψ_F] and with
    ``ends`` also [ended, ended·s_T]: whether the episode ended inside the
    environment, and the state s_T it ended in (0 for an episode the horizon cut).
    A weight of 0 leaves a coordinate out (one the pilot never saw move).

    With several policies the distance also compares the whole log: the policies'
    mean summaries averaged by their ``shares`` of it, weighted by ``log_weights``
    (docs/algorithm.md#several-policies). Each policy's block alone is only as
    precise as its own few episodes; the whole log's block gets more precise as
    the log grows.
    """

    basis: RBFBasis
    data: np.ndarray  # (per_policy × policies,) observed mean summaries
    weights: np.ndarray  # the same shape, ≥ 0
    ends: bool = False
    shares: np.ndarray | None = None  # (policies,), summing to 1; None for one policy
    log_weights: np.ndarray | None = None  # (per_policy,), ≥ 0
    stride: int = 1  # ψ of every stride-th step (feature_expectations)
    #: With ``auto``: each stride tried and the noise it adds (abcrl.auto_stride), for the
    #: result. Not a part of the job: it does not travel, and equal jobs may differ in it.
    stride_noise: tuple[tuple[int, float], ...] | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        check_int("feature stride", self.stride, low=1, high=MAX_FEATURE_STRIDE)
        data = np.asarray(self.data, dtype=np.float64).reshape(-1)
        weights = np.asarray(self.weights, dtype=np.float64).reshape(-1)
        per_policy = self.per_policy
        if data.size % per_policy or not data.size or weights.size != data.size:
            raise ValueError(
                f"a feature summary needs {per_policy} data means and weights per logged policy, "
                f"got {data.size} and {weights.size}"
            )
        if per_policy > MAX_FEATURES or data.size > MAX_SUMMARY:
            raise ValueError(
                f"{per_policy} summary coordinates per policy, {data.size} in all: more than "
                f"{MAX_FEATURES} or {MAX_SUMMARY}"
            )
        if not (np.all(np.abs(data) <= _LARGE) and weights.min() >= 0 and weights.max() <= _LARGE):
            raise ValueError(f"feature summary means must be finite and weights in [0, {_LARGE:g}]")
        object.__setattr__(self, "data", data)
        object.__setattr__(self, "weights", weights)
        if (self.shares is None) != (self.log_weights is None):
            raise ValueError("a feature summary needs both shares and log weights, or neither")
        if self.shares is not None:
            shares = np.asarray(self.shares, dtype=np.float64).reshape(-1)
            log_weights = np.asarray(self.log_weights, dtype=np.float64).reshape(-1)
            if shares.size != self.n_policies or log_weights.size != per_policy:
                raise ValueError(
                    f"a feature summary of {self.n_policies} policies needs as many shares and "
                    f"{per_policy} log weights, got {shares.size} and {log_weights.size}"
                )
            if not (shares.min() > 0 and abs(shares.sum() - 1) < 1e-9):
                raise ValueError("a feature summary's shares must be positive and sum to 1")
            if not (log_weights.min() >= 0 and log_weights.max() <= _LARGE):
                raise ValueError(f"feature summary log weights must be in [0, {_LARGE:g}]")
            object.__setattr__(self, "shares", shares)
            object.__setattr__(self, "log_weights", log_weights)

    @property
    def per_policy(self) -> int:
        """Summary coordinates per logged policy."""
        return 1 + self.basis.n_features + (1 + self.basis.dim if self.ends else 0)

    @property
    def n_policies(self) -> int:
        return self.data.size // self.per_policy

    def distance(self, means: np.ndarray) -> np.ndarray:
        """Distances of rows of simulated mean summaries ``(n, data.size)``.

        One policy: the weighted Euclidean distance. P policies: the whole log's
        block counts P times as much as the policies' blocks together, so that
        neither view's noise drowns the other's (each block's squares average over
        its share of the log)."""
        delta = np.asarray(means, dtype=np.float64) - self.data
        z = delta * self.weights
        if self.shares is not None:
            p = self.n_policies
            whole = np.einsum("npf,p->nf", delta.reshape(len(delta), p, -1), self.shares)
            z = np.hstack([math.sqrt(p / (p + 1)) * whole * self.log_weights,
                           math.sqrt(1 / (p + 1)) * z])  # fmt: skip
        return _norm(z)

    def distance_floor(self, low: np.ndarray, high: np.ndarray) -> np.ndarray:
        """The least distance of any rows of means inside the boxes [low, high] (each
        ``(n, data.size)``): a bound early rejection can use while episodes still run."""
        below, above = np.asarray(low) - self.data, np.asarray(high) - self.data
        nearest = np.maximum(below, 0.0) + np.maximum(-above, 0.0)  # |δ| ≥ this
        z = nearest * self.weights
        if self.shares is not None:
            p = self.n_policies
            lo = np.einsum("npf,p->nf", below.reshape(len(below), p, -1), self.shares)
            hi = np.einsum("npf,p->nf", above.reshape(len(above), p, -1), self.shares)
            whole = np.maximum(lo, 0.0) + np.maximum(-hi, 0.0)
            z = np.hstack([math.sqrt(p / (p + 1)) * whole * self.log_weights,
                           math.sqrt(1 / (p + 1)) * z])  # fmt: skip
        return _norm(z)


def _norm(z: np.ndarray) -> np.ndarray:
    """Each row's Euclidean norm, scaled first: no overflow in the squares."""
    top = np.max(np.abs(z), axis=1, keepdims=True)
    top[top == 0] = 1.0
    z = z / top
    return top[:, 0] * np.sqrt(np.einsum("ij,ij->i", z, z))


def episode_summaries(
    utility: np.ndarray,
    feature_sums: np.ndarray,
    ended: np.ndarray | None = None,
    end_state: np.ndarray | None = None,
) -> np.ndarray:
    """Per episode [utility, ψ-sums], and with ``ended``/``end_state`` (``ends``) also
    [ended, ended·s_T]."""
    if ended is None:
        return np.column_stack([utility, feature_sums])
    ended = np.asarray(ended, dtype=np.float64)
    return np.column_stack([utility, feature_sums, ended, ended[:, None] * end_state])


def mean_summaries(
    per_episode: np.ndarray, n_groups: int, counts: tuple[int, ...] | None = None
) -> np.ndarray:
    """Per group of consecutive episodes (a ticket's N_trj): the mean summary of each
    policy's rows (``counts`` rows each, in order; None: one policy), side by side."""
    grouped = per_episode.reshape(n_groups, per_episode.shape[0] // n_groups, -1)
    counts = counts or (grouped.shape[1],)
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    return np.concatenate(
        [grouped[:, a : a + c].mean(axis=1) for a, c in zip(starts, counts, strict=True)], axis=1
    )


def summary_weights(pilot_means: np.ndarray) -> np.ndarray:
    """One over each coordinate's spread across pilot draws (0 where it never moved)."""
    spread = np.asarray(pilot_means, dtype=np.float64).std(axis=0)
    weights = np.zeros_like(spread)
    moved = spread > 1e-12 * max(1.0, float(np.abs(pilot_means).max()))
    weights[moved] = 1.0 / spread[moved]
    return weights


def ends_scale(n_features: int, state_dim: int) -> np.ndarray:
    """``ends``' extra factor per coordinate of one policy's summary: the F overlapping
    RBF coordinates, one picture of where the episode went, count as one coordinate
    together (1/√F each); the utility, the end rate and each coordinate of the end
    state count as one each. Without it the ψ block outweighs the ends F to D + 1."""
    return np.r_[1.0, np.full(n_features, 1.0 / math.sqrt(n_features)), np.ones(1 + state_dim)]
