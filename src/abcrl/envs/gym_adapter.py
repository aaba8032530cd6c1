"""A gymnasium environment as a class of parametrised simulators.

``gymnasium:CartPole-v1`` with θ = some of the environment's instance
attributes (its physical constants, as in gymnasium's classic-control
environments). abcrl's interface is stateless and batched, so each row is
stepped by one shared environment instance: its θ attributes are set, its
``unwrapped.state`` is set to the row's state, it steps, and the new
``unwrapped.state`` is read back. Termination maps onto a terminal step;
truncation is left to abcrl's own horizon. Randomness: a row's uniform seeds
the instance's generator at reset; the classic-control dynamics are
deterministic after that.

This is a Python loop over rows: CartPole runs at 7·10⁴ env-steps/s on one
core, against 2.6·10⁶ (pendulum) and 2.6·10⁷ (mountain car) for the built-in
vectorised domains (``python benchmarks/gym_steps.py``). Attributes that others
derive from at construction (CartPole's ``masspole`` → ``total_mass``,
``polemass_length``) are not recomputed: name the derived ones in θ as well,
or only ones ``step`` reads directly.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from abcrl.envs.base import Simulator

PREFIX = "gymnasium:"


class GymSimulator(Simulator):
    reset_uniforms = 1
    step_uniforms = 0

    def __init__(
        self,
        env_id: str,
        params: Sequence[str],
        *,
        theta_star: Sequence[float] | None = None,
        low: Sequence[float] | None = None,
        high: Sequence[float] | None = None,
        reward_range: Sequence[float] | None = None,
        state_names: Sequence[str] | None = None,
    ) -> None:
        import gymnasium

        self.env_id = env_id
        self._env = gymnasium.make(env_id).unwrapped
        space = self._env.observation_space
        if not hasattr(self._env.action_space, "n"):
            raise ValueError(f"{env_id}: abcrl needs a Discrete action space")
        if not isinstance(space, gymnasium.spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"{env_id}: abcrl needs a 1-D Box observation space")
        for p in params:
            if not isinstance(getattr(self._env, p, None), (int, float)):
                raise ValueError(f"{env_id}: {p!r} is not a numeric attribute of the environment")
        lo = np.array(space.low if low is None else low, dtype=np.float64)
        hi = np.array(space.high if high is None else high, dtype=np.float64)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError(
                f"{env_id}: the observation bounds {space.low.tolist()} … {space.high.tolist()} "
                "are not all finite; give low and high for the RBF grid and planner starts"
            )
        self.name = PREFIX + env_id
        self.param_names = tuple(params)
        self.theta_star = tuple(
            float(getattr(self._env, p)) for p in params
        ) if theta_star is None else tuple(float(x) for x in theta_star)  # fmt: skip
        if state_names is not None and len(state_names) != lo.size:
            raise ValueError(
                f"{env_id}: state_names has {len(state_names)} names for a {lo.size}-component "
                "observation"
            )
        self.state_names = tuple(state_names or (f"s{i}" for i in range(lo.size)))
        self.n_actions = int(self._env.action_space.n)
        self.reward_range = tuple(reward_range) if reward_range is not None else (-1.0, 1.0)
        self._low, self._high = lo, hi

    def config(self) -> dict[str, Any]:
        """What another process needs to build the same simulator (plain data)."""
        return {
            "params": list(self.param_names),
            "theta_star": list(self.theta_star),
            "low": self._low.tolist(),
            "high": self._high.tolist(),
            "reward_range": list(self.reward_range),
            "state_names": list(self.state_names),
        }

    def state_bounds(self, theta):
        shape = (*np.shape(theta)[:-1], self._low.size)
        return np.broadcast_to(self._low, shape).copy(), np.broadcast_to(self._high, shape).copy()

    def _set(self, row: np.ndarray) -> None:
        for p, v in zip(self.param_names, row, strict=True):
            setattr(self._env, p, float(v))

    def reset(self, theta, u):
        out = np.empty((theta.shape[0], self._low.size), order="F")
        for i in range(theta.shape[0]):
            self._set(theta[i])
            self._env.reset(seed=int(u[i, 0] * 2**31))
            out[i] = np.asarray(self._env.state, dtype=np.float64)
        return out

    def step(self, theta, state, action, u):
        n = theta.shape[0]
        nxt = np.empty((n, self._low.size), order="F")
        reward, terminal = np.empty(n), np.zeros(n, dtype=bool)
        for i in range(n):
            if not np.all(np.isfinite(state[i])):  # a finished row the engine still steps
                nxt[i], reward[i], terminal[i] = state[i], 0.0, True
                continue
            self._set(theta[i])
            self._env.state = np.array(state[i])
            if hasattr(self._env, "steps_beyond_terminated"):  # classic control: a fresh row
                self._env.steps_beyond_terminated = None
            _, r, term, _, _ = self._env.step(int(action[i]))
            nxt[i] = np.asarray(self._env.state, dtype=np.float64)
            reward[i] = r if math.isfinite(r) else 0.0
            terminal[i] = term
        return nxt, reward, terminal
