"""Random streams derived from (seed, purpose, key…) only.

Each use of randomness gets its own stream, so a ticket's θ and episodes never
depend on what else was drawn before it, in which process, or in which block
(docs/algorithm.md#tickets).
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

from abcrl.checks import check_int
from abcrl.limits import check_seed_range


class Purpose(IntEnum):
    """Independent stream families under one job seed."""

    TICKET = 0  # θ_k and its N_trj simulated episodes, keyed by ticket k
    DATA = 1  # the observed episodes drawn from the real environment
    PLAN = 2  # the planner's rollouts in the accepted simulator
    EVAL = 3  # evaluation episodes in the real environment
    PILOT = 4  # the features statistic's pilot draws, keyed by draw i
    ONLINE = 5  # the online loop's round seeds, keyed by round r
    SMC = 6  # ABC-SMC's resampling of a generation's ancestors, keyed by generation g


def check_seed(seed: int) -> int:
    """The seed as an int; anything else, or one the wire and journal cannot hold: ValueError."""
    seed = check_int("seed", seed, low=0)
    check_seed_range(seed)
    return seed


def stream(seed: int, purpose: Purpose, *key: int) -> np.random.Generator:
    """The generator for (seed, purpose, key…): same inputs, same numbers, anywhere.

    PCG64DXSM: numpy's recommended successor to PCG64, and ~30 % faster here.
    """
    ss = np.random.SeedSequence(entropy=check_seed(seed), spawn_key=(int(purpose), *map(int, key)))
    return np.random.Generator(np.random.PCG64DXSM(ss))
