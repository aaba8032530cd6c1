"""The RBF grid basis (docs/algorithm.md#the-rbf-basis), with a constant feature."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from abcrl.checks import check_int


@dataclass(frozen=True)
class RBFBasis:
    """ψ(s) = [1, ψ_1(s) … ψ_{K^D}(s)] with Gaussian bumps on a uniform K-per-dimension grid.

    Cell width Δ = (high − low)/K, centres low + (i + ½)Δ, width β = Δ/2,
    ψ_j(s) = exp(−½ Σ_d ((s_d − c_jd)/β_d)²). The Gaussian is separable, so the
    grid is an outer product of per-dimension factors: D·K exponentials per
    state instead of K^D.
    """

    low: np.ndarray
    high: np.ndarray
    k: int = 4

    def __post_init__(self) -> None:
        low = np.asarray(self.low, dtype=np.float64).reshape(-1)
        high = np.asarray(self.high, dtype=np.float64).reshape(-1)
        if low.shape != high.shape or low.size == 0:
            raise ValueError("basis bounds must be two vectors of the same non-zero length")
        finite = np.all(np.isfinite(low)) and np.all(np.isfinite(high))
        with np.errstate(over="ignore"):  # an overflowing width is refused below
            width_ok = np.all(np.isfinite(high - low))
        if not (finite and np.all(low < high) and width_ok):
            raise ValueError(f"basis bounds need finite low < high, got {low} and {high}")
        check_int("basis k", self.k, low=1)
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)
        object.__setattr__(self, "k", int(self.k))

    @property
    def dim(self) -> int:
        return self.low.size

    @property
    def n_features(self) -> int:
        return 1 + self.k**self.dim

    def centres(self) -> np.ndarray:
        """Per-dimension centres, shape ``(D, K)``."""
        width = (self.high - self.low) / self.k
        return self.low[:, None] + (np.arange(self.k) + 0.5) * width[:, None]

    def features(self, states: np.ndarray) -> np.ndarray:
        """Features ``(n, 1 + K^D)`` of states ``(n, D)``; the last dimension varies fastest.

        Built column by column on contiguous 1-D arrays (the result is
        Fortran-ordered): numpy is slow on arrays whose inner dimension is K = 4.
        """
        beta = 0.5 * (self.high - self.low) / self.k
        return rbf_features(states, self.centres(), 1.0 / beta, self.k)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "rbf", "low": self.low.tolist(), "high": self.high.tolist(), "k": self.k}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RBFBasis:
        if d.get("kind") != "rbf":
            raise ValueError(f"unknown basis kind {d.get('kind')!r}; allowed: rbf")
        return cls(
            np.asarray(d["low"], dtype=np.float64),
            np.asarray(d["high"], dtype=np.float64),
            int(d["k"]),
        )


def rbf_features(states: np.ndarray, centres, inv_beta, k: int) -> np.ndarray:
    """ψ(s), shape ``(n, 1 + K^D)``, for grids given as ``centres[d][i]`` and
    ``inv_beta[d]`` (1/β_d): numbers (one grid, :meth:`RBFBasis.features`) or arrays
    of one value per row (each row its own grid: abcrl.policy_mix). The operations
    and their order are the same either way, so a row gets its own grid's features
    bit for bit.

    The per-dimension factors are multiplied in dimension order, ((f₀ f₁) f₂) f₃, as
    one broadcast product per dimension rather than one product per feature.
    """
    s = np.asarray(states, dtype=np.float64)
    n, dim = s.shape
    factors = np.empty((dim, k, n))
    for d in range(dim):
        col = np.ascontiguousarray(s[:, d])
        for i in range(k):
            z = factors[d, i]
            np.subtract(col, centres[d][i], out=z)
            z *= inv_beta[d]
            z *= z
            z *= -0.5
            np.exp(z, out=z)
    out_t = np.empty((1 + k**dim, n))  # its transpose is the (n, F) Fortran-ordered result
    out_t[0] = 1.0
    product = factors[0]
    for d in range(1, dim):
        into = out_t[1:].reshape(k**d, k, n) if d == dim - 1 else None
        product = np.multiply(product[:, None, :], factors[d][None, :, :], out=into)
        product = product.reshape(k ** (d + 1), n)
    if dim == 1:
        out_t[1:] = product
    return out_t.T
