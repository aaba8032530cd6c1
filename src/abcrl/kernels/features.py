"""The features statistic inside the fast engine: each episode's discounted RBF
feature sums (1 − γ) Σ_t γᵗ ψ(s_t), accumulated as its steps are taken.

ψ is abcrl.basis.RBFBasis on a 2-D state: a constant and K² Gaussian bumps, each
the product of one factor per dimension. The factors' exponential is
:func:`gaussian`, from + − × alone, so numba vectorises it and numpy gives the same
bits; it is within 5e-14 (relative) of libm's.
"""

from __future__ import annotations

import numpy as np

from abcrl.kernels.jit import inline, select

#: Below this exponent a factor is 0 (e^−50 ≈ 2e-22, under any feature's resolution).
_FLOOR = -50.0
# exp r = Σ rⁿ/n! to n = 16 on r = x/64 ∈ [−0.79, 0]: the series' remainder is below
# 5e-17; six squarings then give exp x.
_E = [1.0 / float(np.prod(np.arange(1, n + 1, dtype=np.float64))) for n in range(17)]
_E0, _E1, _E2, _E3, _E4, _E5, _E6, _E7, _E8 = _E[:9]
_E9, _E10, _E11, _E12, _E13, _E14, _E15, _E16 = _E[9:]


@inline
def exp_neg(x):
    """e^x for x ≤ 0 (a float or an array), 0 below e^−50."""
    r = np.maximum(x, _FLOOR) * 0.015625  # x/64, exact
    r2 = r * r
    r4 = r2 * r2
    r8 = r4 * r4
    # Estrin's scheme: short dependency chains for the SIMD lanes
    a = (_E0 + _E1 * r) + r2 * (_E2 + _E3 * r)
    b = (_E4 + _E5 * r) + r2 * (_E6 + _E7 * r)
    c = (_E8 + _E9 * r) + r2 * (_E10 + _E11 * r)
    d = (_E12 + _E13 * r) + r2 * (_E14 + _E15 * r)
    p = (a + r4 * b) + r8 * ((c + r4 * d) + r8 * _E16)
    p = p * p
    p = p * p
    p = p * p
    p = p * p
    p = p * p
    p = p * p
    return select(x < _FLOOR, 0.0, p)


@inline
def gaussian(s, centre, inv_beta):
    """One dimension's factor exp(−½((s − c)/β)²), with RBFBasis's operations."""
    z = (s - centre) * inv_beta
    return exp_neg(z * z * -0.5)


def basis_grid(basis) -> tuple[np.ndarray, np.ndarray]:
    """A 2-D basis as the kernels take it: centres (2, K) and 1/β (2,)."""
    beta = 0.5 * (basis.high - basis.low) / basis.k
    return np.ascontiguousarray(basis.centres()), 1.0 / beta


def accumulate_numpy(sums, x0, x1, live, weight, centres, inv_beta):
    """sums[0] += w, sums[1 + a·K + b] += w·φ₀ₐ(x0)·φ₁ᵦ(x1) for the live rows (in place)."""
    k = centres.shape[1]
    f0 = [gaussian(x0, centres[0, a], inv_beta[0]) for a in range(k)]
    f1 = [gaussian(x1, centres[1, b], inv_beta[1]) for b in range(k)]
    sums[0] += select(live, weight, 0.0)
    for a in range(k):
        for b in range(k):
            sums[1 + a * k + b] += select(live, weight * (f0[a] * f1[b]), 0.0)


@inline
def accumulate_block(sums, x0, x1, live, weight, centres, inv_beta, f0, f1, b0, n):
    """accumulate_numpy on rows b0 … b0 + n − 1, in loops a kernel compiles (f0 and f1
    are (K, ≥ n) scratch arrays)."""
    k = centres.shape[1]
    for a in range(k):
        c0, c1 = centres[0, a], centres[1, a]
        for i in range(n):
            f0[a, i] = gaussian(x0[i], c0, inv_beta[0])
            f1[a, i] = gaussian(x1[i], c1, inv_beta[1])
    s = sums[0, b0 : b0 + n]
    for i in range(n):
        s[i] += select(live[i], weight, 0.0)
    for a in range(k):
        for b in range(k):
            s = sums[1 + a * k + b, b0 : b0 + n]
            fa, fb = f0[a], f1[b]
            for i in range(n):
                s[i] += select(live[i], weight * (fa[i] * fb[i]), 0.0)
