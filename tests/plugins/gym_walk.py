"""A gymnasium environment of a user's own, registered when this module is imported:
a job names it as ``[gymnasium] module = "plugins.gym_walk"``."""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium import spaces


class PluginWalk(gymnasium.Env):
    """x starts in [−0.5, 0.5]; actions push −0.5, 0, +0.5, plus ``drift``; out at |x| ≥ 3."""

    def __init__(self) -> None:
        self.drift = 0.1
        self.state = None
        self.action_space = spaces.Discrete(3)
        self.observation_space = spaces.Box(-5.0, 5.0, (1,), dtype=np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = np.array([self.np_random.uniform(-0.5, 0.5)])
        return self.state.copy(), {}

    def step(self, action):
        x = float(self.state[0]) + 0.5 * (int(action) - 1) + self.drift
        self.state = np.array([x])
        out = abs(x) >= 3.0
        return self.state.copy(), 0.0 if out else -1.0, out, False, {}


gymnasium.register("abcrl-test/PluginWalk-v0", entry_point=PluginWalk, max_episode_steps=200)
