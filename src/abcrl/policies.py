"""Policies: the logged uniformly random policy and LSPI's linear greedy policy.

A policy maps a batch of states, plus ``n_uniforms`` uniforms per row, to
actions. Taking its randomness as uniforms keeps episodes reproducible per row.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np

from abcrl.basis import RBFBasis


class Policy(ABC):
    n_actions: int
    n_uniforms: int

    @abstractmethod
    def act(self, states: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Integer actions ``(n,)`` for states ``(n, D)`` and uniforms ``(n, n_uniforms)``."""

    @abstractmethod
    def to_dict(self) -> dict[str, Any]:
        """Plain arrays and numbers; :func:`policy_from_dict` inverts it."""


@dataclass(frozen=True)
class RandomPolicy(Policy):
    """Each action with probability 1/n_actions, independently at every step."""

    n_actions: int
    n_uniforms: int = 1

    def act(self, states: np.ndarray, u: np.ndarray) -> np.ndarray:
        a = (u[:, 0] * self.n_actions).astype(np.int64)
        return np.minimum(a, self.n_actions - 1, out=a)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "random", "n_actions": self.n_actions}


@dataclass(frozen=True)
class LinearGreedyPolicy(Policy):
    """π(s) = argmax_a φ(s)·w_a over a basis φ; the lowest action wins ties."""

    basis: RBFBasis
    weights: np.ndarray  # (n_actions, n_features)
    n_uniforms: int = 0

    def __post_init__(self) -> None:
        w = np.asarray(self.weights, dtype=np.float64)
        if w.ndim != 2 or w.shape[1] != self.basis.n_features:
            raise ValueError(
                f"weights must have shape (n_actions, {self.basis.n_features}), got {w.shape}"
            )
        if not np.all(np.isfinite(w)):
            bad = tuple(int(i) for i in np.argwhere(~np.isfinite(w))[0])
            raise ValueError(f"policy weights must be finite; weights{list(bad)} = {w[bad]}")
        object.__setattr__(self, "weights", w)

    @property
    def n_actions(self) -> int:  # type: ignore[override]
        return self.weights.shape[0]

    def q_values(self, states: np.ndarray) -> np.ndarray:
        # An elementwise sum in a fixed order, not BLAS: gemv and gemm round
        # differently, and a row's action must not depend on its batch.
        feats = self.basis.features(states)
        q = np.zeros((feats.shape[0], self.n_actions))
        for a in range(self.n_actions):
            col = q[:, a]
            for j, w in enumerate(self.weights[a]):
                col += w * feats[:, j]
        return q

    def act(self, states: np.ndarray, u: np.ndarray | None = None) -> np.ndarray:
        return np.argmax(self.q_values(states), axis=1)

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": "linear-greedy",
            "basis": self.basis.to_dict(),
            "weights": self.weights.tolist(),
        }


def policy_from_dict(d: dict[str, Any]) -> Policy:
    kind = d.get("kind")
    if kind == "random":
        return RandomPolicy(int(d["n_actions"]))
    if kind == "linear-greedy":
        return LinearGreedyPolicy(
            RBFBasis.from_dict(d["basis"]), np.asarray(d["weights"], dtype=np.float64)
        )
    raise ValueError(f"unknown policy kind {kind!r}; allowed: random, linear-greedy")
