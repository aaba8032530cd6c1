"""A user's simulator, outside the package: a walk to an exit, with drift and noise.

Importing this module touches the file named by ``$ABCRL_TEST_IMPORT_MARKER``
(when set), so that a test can tell whether a worker imported it.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from abcrl.envs.base import Simulator, columns
from abcrl.policies import UserPolicy

if os.environ.get("ABCRL_TEST_IMPORT_MARKER"):
    Path(os.environ["ABCRL_TEST_IMPORT_MARKER"]).touch()


class DriftWalk(Simulator):
    """x ∈ [−1, 1] starts in [−0.5, 0.5]; actions push −0.25, 0, +0.25; the exit is x ≥ 1.

    x' = clip(x + push + drift + noise·(2u − 1), −1, 1); reward −1 a step, 0 on
    the step that exits (terminal).
    """

    name = "drift-walk"
    param_names = ("drift", "noise")
    theta_star = (0.02, 0.05)
    state_names = ("x",)
    n_actions = 3
    reward_range = (-1.0, 0.0)
    reset_uniforms = 1
    step_uniforms = 1

    def state_bounds(self, theta):
        shape = (*np.shape(theta)[:-1], 1)
        return np.full(shape, -1.0), np.ones(shape)

    def reset(self, theta, u):
        return columns(theta.shape[0], u[:, 0] - 0.5)

    def step(self, theta, state, action, u):
        push = 0.25 * (np.asarray(action, dtype=np.float64) - 1.0)
        x = state[:, 0] + push + theta[:, 0] + theta[:, 1] * (2.0 * u[:, 0] - 1.0)
        out = x >= 1.0
        x = np.clip(x, -1.0, 1.0)
        return columns(x.size, x), np.where(out, 0.0, -1.0), out


class BrokenWalk(DriftWalk):
    """DriftWalk whose rewards turn NaN when drift > 0.02: a user's simulator with a bug."""

    name = "broken-walk"

    def step(self, theta, state, action, u):
        nxt, reward, out = super().step(theta, state, action, u)
        return nxt, np.where(theta[:, 0] > 0.02, np.nan, reward), out


class StuckWalk(DriftWalk):
    """DriftWalk whose walker never gets out, so every episode runs all H steps; with
    ``$ABCRL_TEST_STEP_SECONDS`` set each step sleeps that long (one ticket of H = 459
    steps at 50 ms: 23 s), in the processes a test starts with it."""

    name = "stuck-walk"

    def step(self, theta, state, action, u):
        if seconds := float(os.environ.get("ABCRL_TEST_STEP_SECONDS", "0")):
            time.sleep(seconds)
        nxt, reward, _ = super().step(theta, state, action, u)
        return np.minimum(nxt, 0.99), np.full(reward.shape, -1.0), np.zeros(reward.shape, bool)


class SlowWalk(DriftWalk):
    """DriftWalk taking 20 ms a step, as a simulator driving another process might.

    Its first step touches the file named by ``$ABCRL_TEST_STEP_MARKER`` (when
    set): a test can tell that a lease of it is being computed.
    """

    name = "slow-walk"

    def step(self, theta, state, action, u):
        marker = os.environ.get("ABCRL_TEST_STEP_MARKER")
        if marker and not os.path.exists(marker):
            Path(marker).touch()
        time.sleep(0.02)
        return super().step(theta, state, action, u)


class PushRight(UserPolicy):
    """A user's logged policy: push right (action 2) with probability ``p``, else stay."""

    n_actions = 3
    n_uniforms = 1

    def __init__(self, p: float) -> None:
        self.p = float(p)

    @classmethod
    def from_params(cls, params):
        return cls(params["p"])

    def params(self):
        return {"p": self.p}

    def act(self, states, u):
        return np.where(u[:, 0] < self.p, 2, 1)


class PushOutside(PushRight):
    """A user's policy with a bug: it pushes with action 7, which drift-walk lacks."""

    def act(self, states, u):
        return np.where(u[:, 0] < self.p, 7, 1)


class PushFails(PushRight):
    """A user's policy whose controller fails."""

    def act(self, states, u):
        raise RuntimeError("controller offline")
