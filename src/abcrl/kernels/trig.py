"""sin and cos from + − × and rint alone, for the compiled engine.

libm's cos is a call per number that no compiler vectorises, and it is most of
a mountain-car step. These are written with operators that mean the same on a
numpy array and on a float inside a numba loop, so the one source gives the same
bits in both (no fused multiply-add: numba compiles without fast-math).

Cody–Waite reduction by π/2 in three parts, then fdlibm's kernel polynomials on
[−π/4, π/4]: within 2 ulp of the true value for |x| ≤ 1e5 (tested); beyond, still
a number in [−1, 1], the same on every kernel.
"""

from __future__ import annotations

import numpy as np

from abcrl.kernels.jit import inline

_TWO_OVER_PI = 6.36619772367581382433e-01
# π/2 = P1 + P2 + P3, P1 and P2 with 33 significant bits (k·P exact for |k| < 2^20).
_P1 = 1.57079632673412561417e00
_P2 = 6.07710050650619224932e-11
_P3 = 2.02226624879595063154e-21
# fdlibm __kernel_sin and __kernel_cos
_S1, _S2, _S3 = -1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04
_S4, _S5, _S6 = 2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10
_C1, _C2, _C3 = 4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05
_C4, _C5, _C6 = -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11


_ONE_OVER_PI = 3.18309886183790671538e-01
# cos r = Σ (−1)ⁿ r²ⁿ/(2n)! to n = 10: the series' remainder is below 2e-17 on |r| ≤ π/2.
_K = [(-1.0) ** n / float(np.prod(np.arange(1, 2 * n + 1, dtype=np.float64))) for n in range(11)]
_K0, _K1, _K2, _K3, _K4, _K5, _K6, _K7, _K8, _K9, _K10 = _K


@inline
def cos(x):
    """cos x of a float or an array, bit for bit the same either way: reduced by π (one
    polynomial, a sign), cheaper than :func:`sin_cos` when sin x is not needed."""
    k = np.rint(x * _ONE_OVER_PI)
    r = ((x - k * (2.0 * _P1)) - k * (2.0 * _P2)) - k * (2.0 * _P3)
    z = r * r
    z2 = z * z
    z4 = z2 * z2
    # Estrin's scheme: short dependency chains, so SIMD lanes are not waiting on latency
    low = (_K0 + _K1 * z) + z2 * (_K2 + _K3 * z)
    mid = (_K4 + _K5 * z) + z2 * (_K6 + _K7 * z)
    high = (_K8 + _K9 * z) + z2 * _K10
    c = low + z4 * (mid + z4 * high)
    odd = k - 2.0 * np.floor(k * 0.5)  # cos(r + kπ) = (−1)ᵏ cos r
    return c - 2.0 * odd * c


@inline
def sin_cos(x):
    """(sin x, cos x) of a float or an array, bit for bit the same either way."""
    k = np.rint(x * _TWO_OVER_PI)
    r = ((x - k * _P1) - k * _P2) - k * _P3
    z = r * r
    s = r + r * z * (_S1 + z * (_S2 + z * (_S3 + z * (_S4 + z * (_S5 + z * _S6)))))
    c = 1.0 - 0.5 * z + z * z * (_C1 + z * (_C2 + z * (_C3 + z * (_C4 + z * (_C5 + z * _C6)))))
    q = k - 4.0 * np.floor(k * 0.25)  # quadrant 0 … 3
    q0, q1, q2, q3 = q == 0.0, q == 1.0, q == 2.0, q == 3.0
    # sin x by quadrant: s, c, −s, −c; cos x: c, −s, −c, s (one term non-zero: exact)
    sin_x = q0 * s + q1 * c - q2 * s - q3 * c
    cos_x = q0 * c - q1 * s - q2 * c + q3 * s
    return sin_x, cos_x
