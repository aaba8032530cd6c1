"""A regular grid over a state box, with multilinear interpolation (grid value iteration).

``cells`` points per dimension, evenly spaced from ``low`` to ``high``
inclusive; points are numbered with the last dimension varying fastest. A
state's value is interpolated from the 2^D corners of its grid cell; states
outside the box are clipped onto it first.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

import numpy as np

from abcrl.checks import check_int

#: Grids are for few state dimensions: 2^D corners per state, cells^D points.
MAX_GRID_DIM = 3


@dataclass(frozen=True)
class Grid:
    low: np.ndarray
    high: np.ndarray
    cells: int = 101

    def __post_init__(self) -> None:
        low = np.asarray(self.low, dtype=np.float64).reshape(-1)
        high = np.asarray(self.high, dtype=np.float64).reshape(-1)
        if low.shape != high.shape or not 0 < low.size <= MAX_GRID_DIM:
            raise ValueError(
                f"a grid's bounds must be two vectors of the same length, 1 … {MAX_GRID_DIM} "
                f"(state dimensions), got {low.size} and {high.size}"
            )
        with np.errstate(over="ignore"):
            ok = np.all(np.isfinite(low) & np.isfinite(high) & np.isfinite(high - low))
        if not (ok and np.all(low < high)):
            raise ValueError(f"a grid's bounds need finite low < high, got {low} and {high}")
        check_int("grid cells", self.cells, low=2)
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)
        object.__setattr__(self, "cells", int(self.cells))

    @property
    def dim(self) -> int:
        return self.low.size

    @property
    def n_points(self) -> int:
        return self.cells**self.dim

    def axes(self) -> list[np.ndarray]:
        return [np.linspace(lo, hi, self.cells) for lo, hi in zip(self.low, self.high, strict=True)]

    def points(self) -> np.ndarray:
        """Every grid point, shape ``(cells^D, D)``, the last dimension varying fastest."""
        mesh = np.meshgrid(*self.axes(), indexing="ij")
        return np.column_stack([m.reshape(-1) for m in mesh])

    def corners(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per state, its cell's 2^D corner points and their multilinear weights, each of
        shape ``(n, 2^D)``; the weights of a row sum to 1."""
        s = np.asarray(states, dtype=np.float64)
        n = s.shape[0]
        last = self.cells - 1
        lower, frac = [], []
        for d in range(self.dim):
            t = (s[:, d] - self.low[d]) / (self.high[d] - self.low[d]) * last
            np.clip(t, 0.0, last, out=t)
            t[np.isnan(t)] = 0.0  # a NaN state (a broken simulator's) reads the first point
            i0 = np.minimum(np.floor(t), last - 1).astype(np.int64)
            lower.append(i0)
            frac.append(t - i0)
        index = np.empty((n, 2**self.dim), dtype=np.int64)
        weight = np.empty((n, 2**self.dim))
        for c, bits in enumerate(itertools.product((0, 1), repeat=self.dim)):
            flat = np.zeros(n, dtype=np.int64)
            w = np.ones(n)
            for d, b in enumerate(bits):
                flat *= self.cells
                flat += lower[d] + b
                w *= frac[d] if b else 1.0 - frac[d]
            index[:, c] = flat
            weight[:, c] = w
        return index, weight

    def interpolate(self, table: np.ndarray, states: np.ndarray) -> np.ndarray:
        """``table`` ``(m, cells^D)`` interpolated at each state: shape ``(n, m)``.

        A sum over the corners in a fixed order, so a row's value does not depend on
        the batch it is in.
        """
        index, weight = self.corners(states)
        out = np.zeros((index.shape[0], table.shape[0]))
        for c in range(index.shape[1]):
            out += table[:, index[:, c]].T * weight[:, c : c + 1]
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"low": self.low.tolist(), "high": self.high.tolist(), "cells": self.cells}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Grid:
        if not isinstance(d, dict) or set(d) != {"low", "high", "cells"}:
            raise ValueError(f"a grid is a table of low, high and cells, got {d!r:.200}")
        return cls(
            np.asarray(d["low"], dtype=np.float64),
            np.asarray(d["high"], dtype=np.float64),
            d["cells"],
        )
