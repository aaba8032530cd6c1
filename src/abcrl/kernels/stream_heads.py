"""The first numbers of many streams at once: what ``abcrl.seeding.stream(seed,
purpose, k)`` would draw first, for a whole block of keys k, without building a
numpy Generator per key.

A Generator costs about 40 µs to build (SeedSequence, then PCG64DXSM's seeding), as
much as a pendulum ticket's episodes on the fast engine, which needs only each
ticket's θ (a box-uniform prior draw) and its 64-bit key, the draw after it. So this
module redoes numpy's SeedSequence mixing, PCG64DXSM's seeding and its DXSM output
on arrays of keys, in uint64 numpy arithmetic (32-bit words; 128-bit products from
32-bit limbs; the stream's j-th state by jump-ahead). The numbers are numpy's, bit
for bit: tests/test_stream_heads.py checks them against numpy's own classes.
"""

from __future__ import annotations

from functools import cache

import numpy as np

_M32 = 0xFFFFFFFF
_M64 = 0xFFFFFFFFFFFFFFFF
# numpy's SeedSequence constants (numpy/random/bit_generator.pyx)
_INIT_A, _MULT_A = 0x43B0D7E5, 0x931E8875
_INIT_B, _MULT_B = 0x8B51F9DD, 0x58F38DED
_MIX_L, _MIX_R = np.uint64(0xCA01F9DD), np.uint64(0x4973F715)
_POOL = 4
# PCG64's 128-bit LCG multiplier (its seeding) and the DXSM variant's 64-bit one
_MULT = 0x2360ED051FC65DA44385DF649FCCF645
_CHEAP = 0xDA942042E4DD58B5
_U = np.uint64
_LOW, _S11, _S16, _S32, _S48 = _U(_M32), _U(11), _U(16), _U(32), _U(48)


def _words(n: int) -> list[int]:
    """numpy's ``_int_to_uint32_array``: little-endian 32-bit words, at least one."""
    out = [n & _M32]
    n >>= 32
    while n:
        out.append(n & _M32)
        n >>= 32
    return out


@cache
def _hash_constants(init: int, mult: int, count: int) -> np.ndarray:
    """SeedSequence's running hash constant before each of ``count`` uses (and after)."""
    c = [init]
    for _ in range(count):
        c.append((c[-1] * mult) & _M32)
    return np.array(c, dtype=np.uint64)


def _hashmix(value: np.ndarray, before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """SeedSequence's hashmix, with the constant's value before and after this use."""
    value = ((value ^ before) * after) & _LOW
    return value ^ (value >> _S16)


def _mix(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    r = (_MIX_L * x - _MIX_R * y) & _LOW
    return r ^ (r >> _S16)


def _pool(entropy: np.ndarray) -> np.ndarray:
    """SeedSequence's ``mix_entropy``: the (4, n) pool of entropy words (W ≥ 4, n)."""
    extra = entropy.shape[0] - _POOL
    c = _hash_constants(_INIT_A, _MULT_A, _POOL + 12 + 4 * extra)[:, None]
    mixer = _hashmix(entropy[:_POOL], c[0:4], c[1:5])
    at = _POOL
    for src in range(_POOL):  # each other word is mixed with this one as it is now
        dst = [d for d in range(_POOL) if d != src]
        h = _hashmix(mixer[src], c[at : at + 3], c[at + 1 : at + 4])
        mixer[dst] = _mix(mixer[dst], h)
        at += 3
    for src in range(_POOL, entropy.shape[0]):
        h = _hashmix(entropy[src][None, :], c[at : at + 4], c[at + 1 : at + 5])
        mixer = _mix(mixer, h)
        at += 4
    return mixer


def _state(pool: np.ndarray) -> np.ndarray:
    """SeedSequence's ``generate_state(4, uint64)``: (4, n) uint64 words."""
    c = _hash_constants(_INIT_B, _MULT_B, 8)[:, None]
    words = _hashmix(pool[np.arange(8) % _POOL], c[:8], c[1:])
    return words[0::2] | (words[1::2] << _S32)


def _mul(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The full 128-bit product of uint64 arrays, as (high, low) words."""
    a_lo, a_hi, b_lo, b_hi = a & _LOW, a >> _S32, b & _LOW, b >> _S32
    ll, lh, hl = a_lo * b_lo, a_lo * b_hi, a_hi * b_lo
    mid = (ll >> _S32) + (lh & _LOW) + (hl & _LOW)
    high = a_hi * b_hi + (lh >> _S32) + (hl >> _S32) + (mid >> _S32)
    return high, (ll & _LOW) | (mid << _S32)


def _mul128(a: tuple, b: tuple) -> tuple[np.ndarray, np.ndarray]:
    """a · b mod 2¹²⁸, each a (high, low) pair of uint64 arrays."""
    high, low = _mul(a[1], b[1])
    return high + a[0] * b[1] + a[1] * b[0], low


def _add128(a: tuple, b: tuple) -> tuple[np.ndarray, np.ndarray]:
    low = a[1] + b[1]
    return a[0] + b[0] + (low < a[1]).astype(np.uint64), low


def _split(x: int) -> tuple[np.ndarray, np.ndarray]:
    return np.uint64(x >> 64), np.uint64(x & _M64)


@cache
def _jumps(count: int) -> tuple[tuple, tuple]:
    """(A_j, B_j) for j < count, the DXSM step taken j times: s_j = A_j·s_0 + B_j·inc."""
    a, b, out_a, out_b = 1, 0, [], []
    for _ in range(count):
        out_a.append(a)
        out_b.append(b)
        a, b = (a * _CHEAP) % 2**128, (b * _CHEAP + 1) % 2**128
    arr = lambda xs, s: np.array([(x >> s) & _M64 for x in xs], dtype=np.uint64)[:, None]  # noqa: E731
    return (arr(out_a, 64), arr(out_a, 0)), (arr(out_b, 64), arr(out_b, 0))


def _outputs(state: np.ndarray, count: int) -> np.ndarray:
    """PCG64DXSM's first ``count`` uint64 outputs (count, n), seeded as numpy seeds it
    from the generated state words: seed = (w0, w1), increment = (w2, w3)."""
    inc = ((state[2] << _U(1)) | (state[3] >> _U(63)), (state[3] << _U(1)) | _U(1))
    s = _add128(inc, (state[0], state[1]))  # pcg64_set_seed: from 0 step, add the seed,
    s = _add128(_mul128(s, _split(_MULT)), inc)  # and step again
    a, b = _jumps(count)
    hi, lo = _add128(_mul128(a, s), _mul128(b, inc))
    hi = hi ^ (hi >> _S32)
    hi = hi * _U(_CHEAP)
    hi = hi ^ (hi >> _S48)
    return hi * (lo | _U(1))


def box_heads(
    seed: int, purpose: int, keys: np.ndarray, low: np.ndarray, high: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """For each key k, what ``stream(seed, purpose, k)`` gives first to
    ``BoxUniform(low, high).sample(rng, 1)`` and then to
    ``rng.integers(2**64, dtype=np.uint64)``: θ (n, P) and the uint64 keys (n,)."""
    keys = np.asarray(keys, dtype=np.int64)
    if keys.ndim != 1 or (keys.size and keys.min() < 0):
        raise ValueError("keys must be a 1-D array of non-negative integers")
    low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    theta, out = np.empty((keys.size, low.size)), np.empty(keys.size, dtype=np.uint64)
    run = _words(seed)
    run += [0] * (_POOL - len(run))  # numpy pads the seed's words when a spawn key follows
    fixed = [*run, *_words(int(purpose))]
    one_word = keys <= _M32
    for part in (np.flatnonzero(one_word), np.flatnonzero(~one_word)):
        if not part.size:
            continue
        k = keys[part].astype(np.uint64)
        rows = [np.full(part.size, w, dtype=np.uint64) for w in fixed] + [k & _LOW]
        if k[0] > _M32:
            rows.append(k >> _S32)
        draws = _outputs(_state(_pool(np.array(rows))), low.size + 1)
        u = (draws[:-1] >> _S11).astype(np.float64) * (1.0 / 9007199254740992.0)
        theta[part] = low + (high - low) * u.T
        out[part] = draws[-1]
    return theta, out
