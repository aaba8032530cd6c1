"""What every domain's step shares in the fast engine: the random logged policy's
action, and a row's bookkeeping after a step (its discounted return, its steps, whether
it ended), with a finished row's numbers left as they are."""

from __future__ import annotations

import numpy as np

from abcrl.kernels.jit import inline, select


@inline
def random_push(u, n_actions):
    """The random policy's action a = min(⌊u·n⌋, n − 1), as the push a − 1."""
    return np.minimum(np.floor(u * n_actions), n_actions - 1.0) - 1.0


@inline
def account(ret, steps, live, ended, disc, reward, done):
    """(return, steps, ended, live) after a step with ``reward`` that ended the episode
    where ``done``; rows not ``live`` before it keep theirs."""
    return (
        ret + select(live, disc * reward, 0.0),
        steps + live,
        ended | (done & live),
        select(done, False, live),
    )
