"""Simulators that break the interface one way each, for tests/test_contract.py.

Each is the built-in pendulum with one fault; ``abcrl envs --check`` and every
job must refuse it in one line naming the method and the value.
"""

from __future__ import annotations

import numpy as np

from abcrl.envs import Pendulum


class WrongStateShape(Pendulum):
    """reset returns one column too many (as a 6-D observation for a 4-D state)."""

    name = "wrong-state-shape"

    def reset(self, theta, u):
        s = super().reset(theta, u)
        return np.hstack([s, s[:, :1]])


class NanReward(Pendulum):
    name = "nan-reward"

    def step(self, theta, state, action, u):
        nxt, r, term = super().step(theta, state, action, u)
        return nxt, np.full_like(r, np.nan), term


class RewardOutOfRange(Pendulum):
    """Rewards of −5 where reward_range says [0, 1]."""

    name = "reward-out-of-range"

    def step(self, theta, state, action, u):
        nxt, r, term = super().step(theta, state, action, u)
        return nxt, r - 5.0, term


class NotDeterministic(Pendulum):
    """Draws its own noise instead of using the uniforms."""

    name = "not-deterministic"

    def step(self, theta, state, action, u):
        nxt, r, term = super().step(theta, state, action, u)
        return nxt + np.random.default_rng().normal(0, 1e-3, nxt.shape), r, term


class Raises(Pendulum):
    name = "raises"

    def step(self, theta, state, action, u):
        raise KeyError("velocity")


class UnusedParameter(Pendulum):
    """θ gains a seventh component that nothing reads."""

    name = "unused-parameter"
    param_names = (*Pendulum.param_names, "colour")
    theta_star = (*Pendulum.theta_star, 1.0)

    def reset(self, theta, u):
        return super().reset(theta[:, :-1], u)

    def step(self, theta, state, action, u):
        return super().step(theta[:, :-1], state, action, u)

    def state_bounds(self, theta):
        return super().state_bounds(theta[..., :-1])

    def step_cost(self, low, high):
        return super().step_cost(low[:-1], high[:-1])


class RareNan(Pendulum):
    """NaN rewards in a narrow band of m, which the contract check's few rows miss."""

    name = "rare-nan"

    def step(self, theta, state, action, u):
        nxt, r, term = super().step(theta, state, action, u)
        band = (theta[:, 0] > 2.60) & (theta[:, 0] < 2.66)
        return nxt, np.where(band, np.nan, r), term


class ShortThetaStar(Pendulum):
    name = "short-theta-star"
    theta_star = Pendulum.theta_star[:-1]


class RareRaise(Pendulum):
    """Raises in a narrow band of m, which the contract check's few rows miss."""

    name = "rare-raise"

    def step(self, theta, state, action, u):
        if np.any((theta[:, 0] > 2.60) & (theta[:, 0] < 2.66)):
            raise RuntimeError("my model blows up here")
        return super().step(theta, state, action, u)


class SysExit(Pendulum):
    name = "sys-exit"

    def reset(self, theta, u):
        raise SystemExit(0)


class RareSysExit(Pendulum):
    """SystemExit in a narrow band of m (not at θ*): on a sampler, mid-job."""

    name = "rare-sys-exit"

    def step(self, theta, state, action, u):
        if np.any((theta[:, 0] > 2.60) & (theta[:, 0] < 2.66)):
            raise SystemExit(3)
        return super().step(theta, state, action, u)


class MutatesTheta(Pendulum):
    """Scales θ in place: the engine's next step would read the changed θ."""

    name = "mutates-theta"

    def step(self, theta, state, action, u):
        out = super().step(theta, state, action, u)
        theta *= 1.5
        return out


class BadBounds(Pendulum):
    name = "bad-bounds"

    def state_bounds(self, theta):
        low, high = super().state_bounds(theta)
        return low[..., :1], high[..., :1]


class StringRewardRange(Pendulum):
    name = "string-reward-range"
    reward_range = ("0", "1")


class Hangs(Pendulum):
    """reset waits on something that never comes."""

    name = "hangs"

    def reset(self, theta, u):
        import time

        time.sleep(3600)
