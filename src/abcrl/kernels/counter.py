"""Counter-based uniforms: the number for (row, counter) is a hash, not a stream.

The fast engine draws the two uniforms of a row's step t as ``h(lo ⊕ m ⊕ s)`` with
``m = h(hi + salt_t)`` and s = 0 or a slot constant, h a 32-bit integer hash
(Wellons' lowbias32), (hi, lo) the row's 64-bit key and salt_t a per-step constant.
Nothing is carried from one draw to the next, so a lockstep loop computes them in
SIMD lanes (32-bit multiplies are native on x86), in any order, and a row's numbers
do not depend on which other rows share its batch. Each uniform has 32 random bits:
(h + ½)·2⁻³², never 0 or 1.

Row keys come from the ticket's own numpy stream (abcrl.seeding), as the ticket's
θ does, through SplitMix64's sequence: 64 bits, so rows of different tickets do not
share numbers in any job that fits the limits.

The same source runs on numpy arrays and on numba scalars: both wrap on
overflow, so both give the same bits.
"""

from __future__ import annotations

import numpy as np

from abcrl.kernels.jit import inline

_M1, _M2 = np.uint32(0x7FEB352D), np.uint32(0x846CA68B)
_S15, _S16 = np.uint32(15), np.uint32(16)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_SM1, _SM2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
_S27, _S30, _S31, _S32 = np.uint64(27), np.uint64(30), np.uint64(31), np.uint64(32)
_LOW32 = np.uint64(0xFFFFFFFF)
_SALT = np.uint64(0x632BE59BD9B4E019)

_SLOT1 = np.uint32(0x5BD1E995)
_UNIT = 2.0**-32

#: Counter 0 draws the start state's pair of uniforms, counter 1 + t step t's.
FIRST_STEP = 1


@inline
def hash32(x):
    """lowbias32: a bijection of uint32 with low bias (Wellons, "Hash Prospector")."""
    x = x ^ (x >> _S16)
    x = np.uint32(x * _M1)
    x = x ^ (x >> _S15)
    x = np.uint32(x * _M2)
    return x ^ (x >> _S16)


@inline
def uniforms(hi, lo, salt):
    """The pair of uniforms in (0, 1) of the row with key (hi, lo) at the counter of
    ``salt``: 32 random bits each."""
    m = lo ^ hash32(np.uint32(hi + salt))
    return (np.float64(hash32(m)) + 0.5) * _UNIT, (np.float64(hash32(m ^ _SLOT1)) + 0.5) * _UNIT


def _mix64(z: np.ndarray) -> np.ndarray:
    """SplitMix64's finaliser on a uint64 array."""
    with np.errstate(over="ignore"):
        z = (z ^ (z >> _S30)) * _SM1
        z = (z ^ (z >> _S27)) * _SM2
    return z ^ (z >> _S31)


def row_keys(ticket_keys: np.ndarray, rows_per_ticket: int) -> tuple[np.ndarray, np.ndarray]:
    """(hi, lo) uint32 arrays of n·rows: row j of ticket i gets SplitMix64's j-th number
    from the ticket's 64-bit key."""
    k = np.asarray(ticket_keys, dtype=np.uint64)[:, None]
    j = np.arange(1, rows_per_ticket + 1, dtype=np.uint64)[None, :]
    with np.errstate(over="ignore"):
        z = _mix64(k + j * _GOLDEN).reshape(-1)
    return (z >> _S32).astype(np.uint32), (z & _LOW32).astype(np.uint32)


def salts(first: int, count: int) -> np.ndarray:
    """(count,) uint32 salts of counters first … first + count − 1."""
    c = np.arange(first, first + count, dtype=np.uint64)
    with np.errstate(over="ignore"):
        return (_mix64(c * _GOLDEN + _SALT) >> _S32).astype(np.uint32)
