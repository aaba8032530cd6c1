"""Inverted pendulum on a cart with six parameters."""

from __future__ import annotations

import numpy as np

from abcrl.envs.base import Simulator, columns

_FORCE = 50.0
_CONTROL_INTERVAL = 0.1
_START_ANGLE = 0.01
_START_VELOCITY = 0.001


class Pendulum(Simulator):
    """Generalised pendulum on a cart, without boundaries (ABC-RL paper §4.1).

    See docs/algorithm.md#pendulum-on-a-cart.

    **Description.** Keep a pole upright on a cart by pushing the cart left or
    right; the controller switches every 0.1 s (Lagoudakis & Parr 2003 form).

    **Parameters** (prior: uniform between θ*/2 and 3θ*/2):

    =====  =====  ================  ======
    name   θ*     prior             unit
    =====  =====  ================  ======
    m      2.0    U(1.0, 3.0)       kg (pendulum)
    M      8.0    U(4.0, 12.0)      kg (cart)
    l      0.5    U(0.25, 0.75)     m
    g      9.8    U(4.9, 14.7)      m/s²
    noise  0.01   U(0.005, 0.015)   N
    dt     0.01   U(0.005, 0.015)   s (Euler substep)
    =====  =====  ================  ======

    **Valid models.** m ≥ 0, M > 0, l > 0, noise ≥ 0 and dt ≥ 1e-4 (at most 1000
    substeps a step); a prior that can draw anything else is refused.

    **Observation space.** (φ, φ̇): angle from upright (rad) and angular velocity
    (rad/s). State bounds φ ∈ [−1.6, 1.6], φ̇ ∈ [−1.5, 1.5].

    **Action space.** Discrete(3): force F ∈ {−50, 0, +50} N.

    **Transition dynamics.** u = F + ν, ν ~ U(−noise, noise), held for the control
    interval; α = 1/(m + M);
    φ̈ = (g sin φ − ½ α m l φ̇² sin 2φ − α u cos φ) / ((4/3) l − α m l cos² φ);
    n = max(1, round(0.1/dt)) forward-Euler substeps φ ← φ + dt φ̇, φ̇ ← φ̇ + dt φ̈.

    **Reward.** +1 while |φ| ≤ π/2 after the step, 0 on the step it falls.

    **Starting state.** φ ~ U(−0.01, 0.01), φ̇ ~ U(−0.001, 0.001).

    **Episode end.** When |φ| > π/2 (terminal), or when the horizon cuts it.
    """

    name = "pendulum"
    param_names = ("m", "M", "l", "g", "noise", "dt")
    theta_star = (2.0, 8.0, 0.5, 9.8, 0.01, 0.01)
    state_names = ("phi", "phi_dot")
    n_actions = 3
    reward_range = (0.0, 1.0)
    reset_uniforms = 2
    step_uniforms = 1
    # dt ≥ 1e-4 keeps a step at most 1000 Euler substeps; l > 0 keeps φ̈'s denominator positive.
    valid = ("m >= 0", "M > 0", "l > 0", "noise >= 0", "dt >= 1e-4")

    _LOW = np.array([-1.6, -1.5])
    _HIGH = np.array([1.6, 1.5])

    def state_bounds(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        shape = (*np.shape(theta)[:-1], 2)
        return np.broadcast_to(self._LOW, shape).copy(), np.broadcast_to(self._HIGH, shape).copy()

    def reset(self, theta: np.ndarray, u: np.ndarray) -> np.ndarray:
        phi = _START_ANGLE * (2.0 * u[:, 0] - 1.0)
        phi_dot = _START_VELOCITY * (2.0 * u[:, 1] - 1.0)
        return columns(theta.shape[0], phi, phi_dot)

    def step_cost(self, low: np.ndarray, high: np.ndarray) -> float:
        """A step is n = max(1, round(0.1/dt)) substeps; the most at the smallest dt."""
        dt = float(low[5])
        return float(self.substeps(np.array([dt]))[0]) if dt > 0 else float("inf")

    @staticmethod
    def substeps(dt: np.ndarray) -> np.ndarray:
        """Euler substeps per control interval, n = max(1, round(0.1/dt))."""
        if not np.all(dt > 0):
            i = int(np.flatnonzero(~(dt > 0))[0])
            raise ValueError(f"pendulum dt must be > 0; row {i} has dt = {dt[i]}")
        return np.maximum(1, np.rint(_CONTROL_INTERVAL / dt)).astype(np.int64)

    def step(self, theta, state, action, u):
        m, cart, length, g = theta[:, 0], theta[:, 1], theta[:, 2], theta[:, 3]
        noise, dt = theta[:, 4], theta[:, 5]
        force = _FORCE * (action - 1.0) + noise * (2.0 * u[:, 0] - 1.0)
        alpha = 1.0 / (m + cart)
        aml = alpha * m * length
        n_sub = self.substeps(dt)
        # Rows need different numbers of substeps (dt is a parameter). Sorted by
        # that number, the rows still integrating at substep i are a prefix, so
        # each substep works on a slice and no row pays for another's dt.
        order = np.argsort(-n_sub, kind="stable")
        # counts[i] = rows with more than i substeps = n − #(n_sub ≤ i)
        counts = n_sub.size - np.cumsum(np.bincount(n_sub))[:-1]
        phi = state[order, 0]
        phi_dot = state[order, 1]
        g_o, aml_o, dt_o = g[order], aml[order], dt[order]
        alpha_force = (alpha * force)[order]
        four_thirds_l = (4.0 / 3.0) * length[order]
        for k in counts.tolist():
            p, pd = phi[:k], phi_dot[:k]
            sin_phi = np.sin(p)
            cos_phi = np.cos(p)
            # ½ α m l φ̇² sin 2φ with sin 2φ = 2 sin φ cos φ
            num = g_o[:k] * sin_phi - aml_o[:k] * pd * pd * sin_phi * cos_phi
            num -= alpha_force[:k] * cos_phi
            acc = num / (four_thirds_l[:k] - aml_o[:k] * cos_phi * cos_phi)
            p += dt_o[:k] * pd
            pd += dt_o[:k] * acc
        out = np.empty((theta.shape[0], 2), order="F")
        out[order, 0] = phi
        out[order, 1] = phi_dot
        fallen = np.abs(out[:, 0]) > 0.5 * np.pi
        reward = 1.0 - fallen
        return out, reward, fallen
