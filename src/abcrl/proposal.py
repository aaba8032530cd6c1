"""ABC-SMC's proposal: a weighted population perturbed by a Gaussian kernel.

A ticket of generation g ≥ 1 draws its θ from it (abcrl.tickets.compute_tickets);
see abcrl.smc for the algorithm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from abcrl.priors import Prior

#: Ticket numbers per generation: ticket i of generation g draws from the stream of
#: number g · GENERATION + i.
GENERATION = 1 << 32
#: Redraws of a perturbed θ outside the prior's support before the ancestor itself is used.
MAX_REDRAWS = 1000
#: The largest population a proposal carries (a job spec holds it), and the most numbers
#: its kernel factors may hold (N × P² for the local kernel).
MAX_POPULATION = 20_000
MAX_KERNEL_VALUES = 1 << 20


@dataclass(frozen=True)
class Proposal:
    """Generation g's proposal: ancestors drawn by weight, then a Gaussian kernel."""

    generation: int
    theta: np.ndarray  # (N, P), the last generation
    weights: np.ndarray  # (N,), summing to 1
    #: Lower Cholesky factors of the kernel's covariance: (1, P, P), one for every
    #: ancestor, or (N, P, P), each ancestor its own (the local kernel).
    chol: np.ndarray

    def __post_init__(self) -> None:
        theta = np.asarray(self.theta, dtype=np.float64)
        w = np.asarray(self.weights, dtype=np.float64)
        chol = np.asarray(self.chol, dtype=np.float64)
        n = theta.shape[0] if theta.ndim == 2 else 0
        p = theta.shape[1] if theta.ndim == 2 else 0
        shape_ok = chol.ndim == 3 and chol.shape[0] in (1, n) and chol.shape[1:] == (p, p)
        if not 1 <= n <= MAX_POPULATION or w.shape != (n,) or not shape_ok:
            raise ValueError(
                f"a proposal is 1 … {MAX_POPULATION} θ rows, one weight each and 1 or N "
                f"P × P kernel factors; got θ {theta.shape}, weights {w.shape}, factors "
                f"{chol.shape}"
            )
        if chol.size > MAX_KERNEL_VALUES:
            raise ValueError(f"a proposal's kernel factors hold at most {MAX_KERNEL_VALUES:,}")
        if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(chol))):
            raise ValueError("a proposal's θ and kernel factors must be finite")
        if not (np.all(w >= 0) and np.isfinite(w.sum()) and w.sum() > 0):
            raise ValueError("a proposal's weights must be finite, ≥ 0 and not all 0")
        diag = np.diagonal(chol, axis1=1, axis2=2)
        if np.any(np.triu(chol, 1)) or np.any(diag <= 0):
            raise ValueError("a proposal's kernel factors must be lower triangular, diagonal > 0")
        if not 1 <= int(self.generation) < 1 << 20:
            raise ValueError(f"a proposal's generation must be 1 … 2²⁰, got {self.generation}")
        object.__setattr__(self, "theta", theta)
        object.__setattr__(self, "weights", w / w.sum())
        object.__setattr__(self, "chol", chol)

    def stream_key(self, index: int) -> int:
        """The ticket stream number of this generation's ticket ``index``."""
        return self.generation * GENERATION + int(index)

    @classmethod
    def of(
        cls, generation: int, theta: np.ndarray, weights: np.ndarray, *,
        distance: np.ndarray | None = None, epsilon: float | None = None,
    ) -> Proposal:  # fmt: skip
        """The global kernel N(θ_j, 2Σ), Σ the population's weighted covariance (Beaumont
        et al. 2009); or, given the population's distances and the next ε, the local one
        (Filippi et al. 2013's optimal local covariance): ancestor i's covariance is
        Σ_j w̃_j (θ_j − θ_i)(θ_j − θ_i)ᵀ over the j with d_j ≤ ε. A direction the
        population does not spread gets a tiny jitter."""
        wide = 2.0 * np.atleast_2d(np.cov(theta, rowvar=False, aweights=weights, bias=True))
        # A floor per direction: a millionth of the population's spread, else of |θ| (a
        # parameter the population does not spread), so every factor exists.
        spread = np.sqrt(np.maximum(np.diag(wide), 0.0))
        floor = np.diag((1e-3 * np.where(spread > 0, spread, np.abs(theta).max(axis=0) + 1e-300))
                        ** 2)  # fmt: skip
        if distance is None:
            return cls(generation, theta, weights, _factor(wide + floor)[None])
        near = distance <= epsilon
        if not near.any():
            near = distance <= distance.min()
        w = weights[near] / weights[near].sum()
        diff = theta[near][None, :, :] - theta[:, None, :]  # (N, M, P)
        cov = np.einsum("m,nma,nmb->nab", w, diff, diff)
        return cls(generation, theta, weights, np.stack([_factor(c + floor) for c in cov]))

    def _factor_of(self, j: int) -> np.ndarray:
        return self.chol[0] if self.chol.shape[0] == 1 else self.chol[j]

    def draw(self, rng: np.random.Generator, prior: Prior) -> np.ndarray:
        """One proposal inside the prior's support, from ``rng`` alone."""
        low, high = prior.support()
        cum = np.cumsum(self.weights)
        for _ in range(MAX_REDRAWS):
            j = min(int(np.searchsorted(cum, rng.random() * cum[-1], side="right")), len(cum) - 1)
            theta = self.theta[j] + self._factor_of(j) @ rng.standard_normal(self.theta.shape[1])
            if np.all((theta >= low) & (theta <= high)) and np.isfinite(
                prior.log_density(theta[None])[0]
            ):
                return theta
        return self.theta[j].copy()

    def log_mixture(self, theta: np.ndarray) -> np.ndarray:
        """log Σ_j w_j K_j(θ | θ_j) up to a constant, shape ``(n,)``."""
        inv = np.linalg.inv(self.chol)  # (1 or N, P, P)
        diff = theta[:, None, :] - self.theta[None, :, :]  # (n, N, P)
        z = np.einsum("jab,njb->nja", np.broadcast_to(inv, (len(self.theta), *inv.shape[1:])),
                      diff)  # fmt: skip
        log_det = np.log(np.diagonal(self.chol, axis1=1, axis2=2)).sum(axis=1)  # (1 or N,)
        log_k = -0.5 * np.sum(z * z, axis=2) - log_det[None, :]
        with np.errstate(divide="ignore"):  # a zero weight is log 0 = −inf: no term
            log_w = np.log(self.weights)
        return log_sum_exp(log_k + log_w[None, :], axis=1)


def log_sum_exp(x: np.ndarray, axis: int | None = None) -> np.ndarray:
    """log Σ exp(x) without overflow (scipy.special.logsumexp's, without importing scipy
    into every worker's start: a third of a second)."""
    m = np.max(x, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):  # all terms −inf: the log of 0 is −inf
        out = np.log(np.sum(np.exp(x - m), axis=axis, keepdims=True)) + m
    return out.squeeze() if axis is None else np.squeeze(out, axis=axis)


def _factor(cov: np.ndarray) -> np.ndarray:
    """The lower Cholesky factor of a covariance that rounding may have left indefinite:
    its symmetric part with eigenvalues below 10⁻¹² of the largest raised to that."""
    sym = 0.5 * (cov + cov.T)
    try:
        return np.linalg.cholesky(sym)
    except np.linalg.LinAlgError:
        vals, vecs = np.linalg.eigh(sym)
        vals = np.maximum(vals, 1e-12 * max(float(vals.max()), 1e-300))
        return np.linalg.cholesky((vecs * vals) @ vecs.T)
