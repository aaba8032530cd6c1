"""Env-steps per second per core, both domains, logged random policy, RNG included.

The ticket engine (``compute_tickets``: a block of tickets × N_trj episodes in
lockstep, each ticket with its own stream) against the same dynamics stepped
one episode at a time the way a gymnasium classic-control ``Env.step`` does
(Python floats, ``random.Random``). Same work: N_trj = 100, H = 459.
"""

from __future__ import annotations

import argparse
import math
import random
import statistics
import time

from _common import header, pin_to_one_core

pin_to_one_core()

import numpy as np  # noqa: E402

from abcrl import envs  # noqa: E402
from abcrl.policies import RandomPolicy  # noqa: E402
from abcrl.rollout import utility_range  # noqa: E402
from abcrl.statistics import UtilityStatistic  # noqa: E402
from abcrl.tickets import LoggedPolicy, TicketJob, compute_tickets  # noqa: E402


class ScalarMountainCar:
    """Gymnasium-style: one episode, Python floats, an RNG call per step."""

    def __init__(self, theta, rng):
        self.t, self.rng = theta, rng

    def reset(self):
        x_max, x_min, v_max, v_min = self.t[:4]
        self.x = x_min + (x_max - x_min) * self.rng.random()
        self.v = v_min + (v_max - v_min) * self.rng.random()

    def step(self, a):
        x_max, x_min, v_max, v_min, accel, gravity, noise = self.t
        u = (a - 1) + noise * (2 * self.rng.random() - 1)
        v = min(max(self.v + accel * u - gravity * math.cos(3 * self.x), v_min), v_max)
        x = self.x + v
        if x < x_min:
            x, v = x_min, 0.0
        done = x >= x_max
        if done:
            x = x_max
        self.x, self.v = x, v
        return (0.0 if done else -1.0), done


class ScalarPendulum:
    def __init__(self, theta, rng):
        self.t, self.rng = theta, rng

    def reset(self):
        self.phi = 0.01 * (2 * self.rng.random() - 1)
        self.dphi = 0.001 * (2 * self.rng.random() - 1)

    def step(self, a):
        m, cart, length, g, noise, dt = self.t
        force = 50.0 * (a - 1) + noise * (2 * self.rng.random() - 1)
        alpha = 1.0 / (m + cart)
        phi, dphi = self.phi, self.dphi
        for _ in range(max(1, round(0.1 / dt))):
            acc = (
                g * math.sin(phi)
                - 0.5 * alpha * m * length * dphi * dphi * math.sin(2 * phi)
                - alpha * force * math.cos(phi)
            ) / (4.0 / 3.0 * length - alpha * m * length * math.cos(phi) ** 2)
            phi, dphi = phi + dt * dphi, dphi + dt * acc
        self.phi, self.dphi = phi, dphi
        fallen = abs(phi) > math.pi / 2
        return (0.0 if fallen else 1.0), fallen


SCALAR = {"mountain-car": ScalarMountainCar, "pendulum": ScalarPendulum}


def engine_rate(name: str, tickets: int, repeats: int) -> tuple[float, int]:
    sim = envs.make(name)
    job = TicketJob(
        simulator=sim,
        prior=sim.default_prior(),
        logged=(LoggedPolicy(RandomPolicy(3), 100, 0.0, 100),),
        statistic=UtilityStatistic("utility", 0.5, utility_range(sim.reward_range, 0.99, 459)),
        n_trj=100,
        horizon=459,
        gamma=0.99,
        seed=1,
    )
    # Count the steps the engine takes for the same tickets with a scalar replay.
    rates = []
    steps = 0
    for r in range(repeats):
        t0 = time.perf_counter()
        res = compute_tickets(job, r * tickets, (r + 1) * tickets)
        dt = time.perf_counter() - t0
        steps = count_steps(sim, job, res)
        rates.append(steps / dt)
    return statistics.median(rates), steps


def count_steps(sim, job, res) -> int:
    from abcrl.rollout import simulate
    from abcrl.seeding import Purpose, stream

    rows = np.repeat(res.theta, job.n_trj, axis=0)
    streams = [stream(job.seed, Purpose.TICKET, int(k)) for k in res.ticket]
    for rng in streams:  # the prior draw comes first on each stream
        job.prior.sample(rng, 1)
    ep = simulate(sim, rows, job.policies, streams, horizon=job.horizon, gamma=job.gamma)
    return int(ep.length.sum())


def scalar_rate(name: str, episodes: int) -> float:
    sim = envs.make(name)
    rng = random.Random(0)
    thetas = sim.default_prior().sample(np.random.default_rng(0), episodes).tolist()
    steps = 0
    t0 = time.perf_counter()
    for theta in thetas:
        env = SCALAR[name](theta, rng)
        env.reset()
        for _ in range(459):
            a = rng.randrange(3)
            _, done = env.step(a)
            steps += 1
            if done:
                break
    return steps / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--tickets", type=int, default=200, help="tickets per block (× 100 episodes)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--scalar-episodes", type=int, default=300)
    args = p.parse_args()
    header("env-steps per second on one core, logged random policy, RNG included")
    print(f"{'domain':14s} {'engine steps/s':>15s} {'scalar steps/s':>15s} {'ratio':>7s}")
    for name in ("mountain-car", "pendulum"):
        fast, _ = engine_rate(name, args.tickets, args.repeats)
        slow = scalar_rate(name, args.scalar_episodes * (10 if name == "pendulum" else 1))
        print(f"{name:14s} {fast:15.3g} {slow:15.3g} {fast / slow:6.0f}×")
    print(
        f"(engine: blocks of {args.tickets} tickets × 100 episodes, median of {args.repeats}; "
        "mountain car target ≥ 3e7)"
    )


if __name__ == "__main__":
    main()
