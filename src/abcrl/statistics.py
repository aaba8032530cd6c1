"""Distances between observed and simulated utilities (docs/algorithm.md#statistics).

``hoeffding`` is the paper's eq. 3.1: |Û_dat − Û_k| minus a Hoeffding bound, a
lower bound on the true utility gap with probability ≥ 1 − δ. ``utility`` drops
the bound term. With the paper's U_range the bound (≈ 11.7 at N_dat = N_trj = 100)
exceeds the pendulum prior's whole spread of values, so ``hoeffding`` accepts
the first draw there; ``utility`` grows more selective with data. Reports must
say which one was used.

``features`` goes beyond the paper (its proposed future work; docs/algorithm.md#features): each
episode is summarised by its utility and its discounted feature expectation
(1 − γ) Σ_t γ^t ψ(s_t) over the planner's RBF basis, and the distance is the
Euclidean norm of the weighted differences of the means. The weights are one
over each coordinate's spread across a pilot sample of prior draws, so that
every coordinate counts in units of how much the prior moves it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from abcrl.basis import RBFBasis
from abcrl.limits import MAX_FEATURES

#: Bound on summary means and weights: far beyond any real one, and it keeps
#: every distance finite.
_LARGE = 1e100

STATISTICS = ("hoeffding", "utility", "features")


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
    """d_k = |Û_dat − Û_k| − bound, with every input of the bound explicit."""

    name: str
    n_dat: int
    n_trj: int
    delta: float
    u_range: float

    def __post_init__(self) -> None:
        if self.name not in STATISTICS:
            raise ValueError(f"unknown statistic {self.name!r}; allowed: {', '.join(STATISTICS)}")
        hoeffding_bound(self.n_dat, self.n_trj, self.delta, self.u_range)  # validates the inputs

    @property
    def bound(self) -> float:
        if self.name != "hoeffding":
            return 0.0
        return hoeffding_bound(self.n_dat, self.n_trj, self.delta, self.u_range)

    def distance(self, data_mean: float, sim_mean: np.ndarray) -> np.ndarray:
        return np.abs(data_mean - np.asarray(sim_mean, dtype=np.float64)) - self.bound

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "n_dat": self.n_dat,
            "n_trj": self.n_trj,
            "delta": self.delta,
            "u_range": self.u_range,
            "bound": self.bound,
        }


def feature_expectations(transitions, n_episodes: int, basis: RBFBasis, gamma: float) -> np.ndarray:
    """Per episode, (1 − γ) Σ_t γ^t ψ(s_t), from transitions recorded in step order."""
    order = np.argsort(transitions.episode, kind="stable")
    ep = transitions.episode[order]
    starts = np.r_[0, np.flatnonzero(np.diff(ep)) + 1] if ep.size else np.zeros(0, np.int64)
    t = np.arange(ep.size) - np.repeat(starts, np.diff(np.r_[starts, ep.size]))
    weighted = basis.features(transitions.state[order]) * ((1 - gamma) * gamma**t)[:, None]
    out = np.zeros((n_episodes, basis.n_features))
    np.add.at(out, ep, weighted)
    return out


@dataclass(frozen=True)
class FeatureSummary:
    """What the ``features`` statistic compares: observed means and each coordinate's weight.

    Coordinates are [utility, ψ_0 … ψ_F]; a weight of 0 leaves a coordinate out
    (one the pilot never saw move).
    """

    basis: RBFBasis
    data: np.ndarray  # (1 + F,) observed mean summary
    weights: np.ndarray  # (1 + F,) ≥ 0

    def __post_init__(self) -> None:
        data = np.asarray(self.data, dtype=np.float64).reshape(-1)
        weights = np.asarray(self.weights, dtype=np.float64).reshape(-1)
        if data.size != 1 + self.basis.n_features or weights.size != data.size:
            raise ValueError(
                f"a feature summary needs {1 + self.basis.n_features} data means and weights, "
                f"got {data.size} and {weights.size}"
            )
        if data.size > MAX_FEATURES:
            raise ValueError(f"{data.size} summary coordinates, more than {MAX_FEATURES}")
        if not (np.all(np.abs(data) <= _LARGE) and weights.min() >= 0 and weights.max() <= _LARGE):
            raise ValueError(f"feature summary means must be finite and weights in [0, {_LARGE:g}]")
        object.__setattr__(self, "data", data)
        object.__setattr__(self, "weights", weights)

    def distance(self, means: np.ndarray) -> np.ndarray:
        """Distances of rows of simulated mean summaries ``(n, 1 + F)``."""
        z = (np.asarray(means, dtype=np.float64) - self.data) * self.weights
        top = np.max(np.abs(z), axis=1, keepdims=True)  # scaled: no overflow in the squares
        top[top == 0] = 1.0
        z /= top
        return top[:, 0] * np.sqrt(np.einsum("ij,ij->i", z, z))


def mean_summaries(utility: np.ndarray, feature_sums: np.ndarray, n_groups: int) -> np.ndarray:
    """Per group of consecutive episodes (a ticket's N_trj): the mean [utility, ψ-sums]."""
    per_episode = np.column_stack([utility, feature_sums])
    return per_episode.reshape(n_groups, utility.size // n_groups, -1).mean(axis=1)


def summary_weights(pilot_means: np.ndarray) -> np.ndarray:
    """One over each coordinate's spread across pilot draws (0 where it never moved)."""
    spread = np.asarray(pilot_means, dtype=np.float64).std(axis=0)
    weights = np.zeros_like(spread)
    moved = spread > 1e-12 * max(1.0, float(np.abs(pilot_means).max()))
    weights[moved] = 1.0 / spread[moved]
    return weights
