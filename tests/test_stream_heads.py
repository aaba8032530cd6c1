"""kernels.stream_heads draws what numpy's generators would: for every seed, purpose
and key, the same θ (a box prior's draw) and the same next 64-bit key, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from abcrl.kernels.stream_heads import box_heads
from abcrl.priors import BoxUniform
from abcrl.seeding import Purpose, stream

SEEDS = [0, 1, 7, 12345, 2**31, 2**32 - 1, 2**32, 2**40 + 3, 2**63 - 1]
EDGE_KEYS = [0, 1, 2, 255, 2**16, 2**31, 2**32 - 1, 2**32, 2**32 + 1, 2**47, 2**63 - 1]


def numpy_heads(seed: int, purpose: Purpose, keys, prior: BoxUniform):
    theta, out = [], []
    for k in keys:
        rng = stream(seed, purpose, int(k))
        theta.append(prior.sample(rng, 1)[0])
        out.append(rng.integers(2**64, dtype=np.uint64))
    return np.array(theta), np.array(out, dtype=np.uint64)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("dim", [1, 6, 7, 12])
def test_the_heads_are_numpys_own_numbers(seed, dim):
    rng = np.random.default_rng(seed % 1000 + dim)
    low = rng.uniform(-5, 5, dim)
    prior = BoxUniform(low, low + rng.uniform(0.1, 3, dim))
    keys = np.r_[EDGE_KEYS, rng.integers(0, 2**63 - 1, 20), np.arange(40)]
    rng.shuffle(keys)  # one- and two-word keys mixed in one block
    theta, out = box_heads(seed, Purpose.TICKET, keys, prior.low, prior.high)
    want_theta, want_out = numpy_heads(seed, Purpose.TICKET, keys, prior)
    assert np.array_equal(theta, want_theta)
    assert np.array_equal(out, want_out)


@pytest.mark.parametrize("purpose", list(Purpose))
def test_every_purpose_keys_its_own_streams(purpose):
    prior = BoxUniform(np.zeros(3), np.ones(3))
    keys = np.arange(0, 3000, 97)
    theta, out = box_heads(11, purpose, keys, prior.low, prior.high)
    want_theta, want_out = numpy_heads(11, purpose, keys, prior)
    assert np.array_equal(theta, want_theta) and np.array_equal(out, want_out)


def test_an_empty_block_and_bad_keys():
    theta, out = box_heads(1, Purpose.TICKET, np.array([], np.int64), np.zeros(2), np.ones(2))
    assert theta.shape == (0, 2) and out.shape == (0,)
    with pytest.raises(ValueError, match="non-negative"):
        box_heads(1, Purpose.TICKET, np.array([3, -1]), np.zeros(2), np.ones(2))
