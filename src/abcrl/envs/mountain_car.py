"""Mountain car with all seven physical constants as parameters."""

from __future__ import annotations

import numpy as np

from abcrl.envs.base import Simulator, columns


class MountainCar(Simulator):
    """Generalised mountain car (Sutton & Barto 1998; ABC-RL paper §4.1).

    See docs/algorithm.md#mountain-car.

    **Description.** An under-powered car in a valley must reach the top of the
    right hill by rocking back and forth. Every constant of the dynamics is a
    parameter, so a prior over θ is a class of mountain cars.

    **Parameters** (prior: uniform between θ*/2 and 3θ*/2, interval ordered for
    negative θ*):

    =========  =======  ======================  ==============
    name       θ*       prior                   unit
    =========  =======  ======================  ==============
    x_max      0.5      U(0.25, 0.75)           position (goal)
    x_min      −1.2     U(−1.8, −0.6)           position (wall)
    v_max      0.07     U(0.035, 0.105)         position/step
    v_min      −0.07    U(−0.105, −0.035)       position/step
    accel      0.001    U(0.0005, 0.0015)       velocity/step per unit push
    gravity    0.0025   U(0.00125, 0.00375)     velocity/step
    noise      0.2      U(0.1, 0.3)             push units
    =========  =======  ======================  ==============

    **Valid models.** x_min < x_max, v_min < v_max and noise ≥ 0 (a non-empty
    state box); a prior that can draw anything else is refused.

    **Observation space.** (x, v) with x ∈ [x_min, x_max], v ∈ [v_min, v_max] of
    the model; these are also the state bounds.

    **Action space.** Discrete(3): push u₀ = a − 1 ∈ {−1, 0, +1}.

    **Transition dynamics.** u = u₀ + ν, ν ~ U(−noise, noise);
    v' = clip(v + accel·u − gravity·cos(3x), v_min, v_max); x' = x + v'.
    If x' < x_min: x' = x_min, v' = 0. If x' ≥ x_max: x' = x_max, goal.

    **Reward.** −1 on every step that does not reach the goal, 0 on the one that does.

    **Starting state.** Uniform over the model's box [x_min, x_max] × [v_min, v_max].

    **Episode end.** On reaching the goal (terminal), or when the horizon cuts it.
    """

    name = "mountain-car"
    param_names = ("x_max", "x_min", "v_max", "v_min", "accel", "gravity", "noise")
    theta_star = (0.5, -1.2, 0.07, -0.07, 0.001, 0.0025, 0.2)
    state_names = ("x", "v")
    n_actions = 3
    reward_range = (-1.0, 0.0)
    reset_uniforms = 2
    step_uniforms = 1
    valid = ("x_min < x_max", "v_min < v_max", "noise >= 0")

    def state_bounds(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        theta = np.asarray(theta, dtype=np.float64)
        low = np.stack([theta[..., 1], theta[..., 3]], axis=-1)
        high = np.stack([theta[..., 0], theta[..., 2]], axis=-1)
        return low, high

    def reset(self, theta: np.ndarray, u: np.ndarray) -> np.ndarray:
        x_max, x_min, v_max, v_min = theta[:, 0], theta[:, 1], theta[:, 2], theta[:, 3]
        x = x_min + (x_max - x_min) * u[:, 0]
        v = v_min + (v_max - v_min) * u[:, 1]
        return columns(theta.shape[0], x, v)

    def step(self, theta, state, action, u):
        # Written with out= buffers: this is the innermost loop of ABC on mountain car.
        n = theta.shape[0]
        x_max, x_min, v_max, v_min = theta[:, 0], theta[:, 1], theta[:, 2], theta[:, 3]
        accel, gravity, noise = theta[:, 4], theta[:, 5], theta[:, 6]
        x, v = state[:, 0], state[:, 1]
        out = np.empty((n, 2), order="F")
        x_new, v_new = out[:, 0], out[:, 1]
        tmp = np.multiply(u[:, 0], 2.0)
        tmp -= 1.0
        tmp *= noise  # ν ~ U(−noise, noise)
        np.subtract(action, 1.0, out=v_new)
        v_new += tmp  # u = u₀ + ν
        v_new *= accel
        v_new += v
        # cos 3x = cos x (4 cos² x − 3): the same number to rounding, and numpy's
        # cos is twice as fast on |x| < 2 as on |3x| < 6.
        c = np.cos(x)
        np.multiply(c, c, out=tmp)
        tmp *= 4.0
        tmp -= 3.0
        tmp *= c
        tmp *= gravity
        v_new -= tmp
        np.minimum(v_new, v_max, out=v_new)
        np.maximum(v_new, v_min, out=v_new)
        np.add(x, v_new, out=x_new)
        # Walls as arithmetic, not masked assignment: several times faster in numpy.
        left = x_new < x_min
        np.maximum(x_new, x_min, out=x_new)
        v_new *= ~left
        goal = x_new >= x_max
        np.minimum(x_new, x_max, out=x_new)
        reward = goal - 1.0
        return out, reward, goal
