"""Env-steps/s of a gymnasium environment through the adapter, beside the built-in domains.

The adapter steps one shared instance row by row (a Python loop); the built-in
domains step a whole batch with numpy. Same engine, same random policy, one core.

    python benchmarks/gym_steps.py
"""

from __future__ import annotations

import time

import numpy as np
from _common import header, pin_to_one_core

from abcrl import envs
from abcrl.policies import RandomPolicy
from abcrl.rollout import simulate
from abcrl.seeding import Purpose, stream


def rate(sim, rows: int, horizon: int = 459) -> float:
    theta = np.tile(sim.theta_star_array(), (rows, 1))
    t0 = time.perf_counter()
    ep = simulate(sim, theta, RandomPolicy(sim.n_actions), [stream(0, Purpose.TICKET, 0)],
                  horizon=horizon, gamma=0.99)  # fmt: skip
    return float(ep.length.sum()) / (time.perf_counter() - t0)


def main() -> None:
    pin_to_one_core()
    header("env-steps/s: gymnasium adapter vs built-in domains, random policy, one core")
    cart = envs.make("gymnasium:CartPole-v1", config={"params": ["length"], "low": [-2.4, -3,
                     -0.21, -3.5], "high": [2.4, 3, 0.21, 3.5]})  # fmt: skip
    rows = {"gymnasium:CartPole-v1": (cart, 2000), "pendulum": (envs.make("pendulum"), 20000),
            "mountain-car": (envs.make("mountain-car"), 2000)}  # fmt: skip
    base = None
    for name, (sim, n) in rows.items():
        r = rate(sim, n)
        base = base or r
        print(f"{name:24s} {r:12.3g} steps/s   {r / base:7.1f}× the adapter")


if __name__ == "__main__":
    main()
