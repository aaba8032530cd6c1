"""Per-row scalar references written straight from docs/algorithm.md#domains, in plain Python.

They share no code with the vectorised simulators, so a test that compares the
two checks the numpy implementation, not a copy of it.
"""

from __future__ import annotations

import math


def mountain_car_step(theta, x, v, a, u):
    x_max, x_min, v_max, v_min, accel, gravity, noise = theta
    push = (a - 1) + noise * (2 * u - 1)
    v2 = v + accel * push - gravity * math.cos(3 * x)
    v2 = min(max(v2, v_min), v_max)
    x2 = x + v2
    if x2 < x_min:
        x2, v2 = x_min, 0.0
    if x2 >= x_max:
        return (x_max, v2), 0.0, True
    return (x2, v2), -1.0, False


def pendulum_step(theta, phi, dphi, a, u):
    m, cart, length, g, noise, dt = theta
    force = 50.0 * (a - 1) + noise * (2 * u - 1)
    alpha = 1.0 / (m + cart)
    n = max(1, round(0.1 / dt))
    for _ in range(n):
        acc = (
            g * math.sin(phi)
            - 0.5 * alpha * m * length * dphi**2 * math.sin(2 * phi)
            - alpha * force * math.cos(phi)
        ) / (4.0 / 3.0 * length - alpha * m * length * math.cos(phi) ** 2)
        phi, dphi = phi + dt * dphi, dphi + dt * acc
    fallen = abs(phi) > math.pi / 2
    return (phi, dphi), (0.0 if fallen else 1.0), fallen
