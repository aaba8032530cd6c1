"""A toy simulator whose ABC posterior is known in closed form."""

from __future__ import annotations

import numpy as np

from abcrl.envs.base import Simulator, columns
from abcrl.priors import BoxUniform, Prior


class BernoulliBandit(Simulator):
    """One-step episodes with reward 1 with probability p, else 0.

    Û_k over N_trj episodes is Binomial(N_trj, p)/N_trj, so with a uniform prior
    the ABC posterior for |Û_dat − Û_k| < ε is an equal-weight mixture of
    Beta(j + 1, N_trj − j + 1) over the accepted counts j.
    """

    name = "bernoulli-bandit"
    param_names = ("p",)
    theta_star = (0.3,)
    state_names = ("s",)
    n_actions = 1
    reward_range = (0.0, 1.0)
    reset_uniforms = 0
    step_uniforms = 1

    def __init__(self, low: float = 0.0, high: float = 1.0) -> None:
        self._prior = BoxUniform(np.array([low]), np.array([high]), ("p",))

    def default_prior(self) -> Prior:
        return self._prior

    def state_bounds(self, theta):
        shape = (*np.shape(theta)[:-1], 1)
        return np.zeros(shape), np.ones(shape)

    def reset(self, theta, u):
        return columns(theta.shape[0], np.zeros(theta.shape[0]))

    def step(self, theta, state, action, u):
        reward = (u[:, 0] < theta[:, 0]).astype(np.float64)
        return state.copy(), reward, np.ones(theta.shape[0], dtype=bool)
