"""Distances between observed and simulated utilities (SPEC §2).

``hoeffding`` is the paper's eq. 3.1: |Û_dat − Û_k| minus a Hoeffding bound, a
lower bound on the true utility gap with probability ≥ 1 − δ. ``utility`` drops
the bound term. With the paper's U_range the bound (≈ 11.7 at N_dat = N_trj = 100)
exceeds the pendulum prior's whole spread of values, so ``hoeffding`` accepts
the first draw there; ``utility`` grows more selective with data. Reports must
say which one was used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

STATISTICS = ("hoeffding", "utility")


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
        if self.name == "utility":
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
