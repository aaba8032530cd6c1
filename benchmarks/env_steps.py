"""Env-steps per second per core, both domains, logged random policy, RNG included.

The ticket engines (``compute_tickets``: a block of tickets × N_trj episodes in
lockstep): the reference engine, the fast engine through numpy, and the fast engine
compiled by numba, on the same tickets in each repeat (same θ, same N_trj = 100,
H = 459, one core, every engine warmed first), the last also with a numpy generator
built per ticket for its θ and key ("numba, streams": equal work, the same numbers
as the bulk draw of abcrl.kernels.stream_heads); and the same dynamics stepped one
episode at a time the way a gymnasium classic-control ``Env.step`` does (Python
floats, ``random.Random``). The engines draw other random numbers, so their episodes
(and step counts) differ: each rate is its own steps over its own seconds.
"""

from __future__ import annotations

import argparse
import math
import os
import random
import statistics
import sys
import time

from _common import header, pin_to_one_core

pin_to_one_core()

import numpy as np  # noqa: E402

from abcrl import envs, tickets  # noqa: E402
from abcrl.kernels import jit  # noqa: E402
from abcrl.kernels.engine import simulate_fast, ticket_keys  # noqa: E402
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


def ticket_job(name: str, engine: str = "reference") -> TicketJob:
    sim = envs.make(name)
    return TicketJob(
        simulator=sim,
        prior=sim.default_prior(),
        logged=(LoggedPolicy(RandomPolicy(3), 100, 0.0, 100),),
        statistic=UtilityStatistic("utility", 0.5, utility_range(sim.reward_range, 0.99, 459)),
        n_trj=100,
        horizon=459,
        gamma=0.99,
        seed=1,
        engine=engine,
    )


#: The engines compared: (label, the job's engine, whether numba's kernels run, whether
#: the tickets' θ and keys are drawn in bulk, abcrl.kernels.stream_heads).
ENGINES = (
    ("reference", "reference", False, True),
    ("fast (numpy)", "fast", False, True),
    ("numba, streams", "fast", True, False),
    ("fast (numba)", "fast", True, True),
)


def engine_rates(name: str, tickets: int, repeats: int) -> dict[str, list[float]]:
    """Steps/s of each engine on blocks r·tickets … (r + 1)·tickets, r < repeats."""
    rates: dict[str, list[float]] = {label: [] for label, *_ in ENGINES}
    for _, engine, compiled, bulk in ENGINES:  # warm-up: numba compiles, caches fill
        with kernels(compiled, bulk):
            compute_tickets(ticket_job(name, engine), 10**6, 10**6 + 20)
    for r in range(repeats):
        for label, engine, compiled, bulk in ENGINES:
            job = ticket_job(name, engine)
            with kernels(compiled, bulk):
                t0 = time.perf_counter()
                res = compute_tickets(job, r * tickets, (r + 1) * tickets)
                dt = time.perf_counter() - t0
            rates[label].append(count_steps(job.simulator, job, res) / dt)
    return rates


def engine_rate(name: str, tickets: int, repeats: int) -> tuple[float, int]:
    """The reference engine's median steps/s (benchmarks/compiled_limit.py uses it)."""
    return statistics.median(engine_rates(name, tickets, repeats)["reference"]), 0


class kernels:
    """Run the fast engine's compiled kernels (or its numpy ones) inside the block, its
    tickets' θ and keys drawn in bulk (or from a generator per ticket)."""

    def __init__(self, compiled: bool, bulk: bool = True) -> None:
        self.compiled, self.bulk = compiled, bulk

    def __enter__(self) -> None:
        self.old = os.environ.pop("ABCRL_NO_NUMBA", None)
        self.old_bulk = tickets.BULK_HEADS_FROM
        if not self.compiled:
            os.environ["ABCRL_NO_NUMBA"] = "1"
        if not self.bulk:
            tickets.BULK_HEADS_FROM = 2**62

    def __exit__(self, *exc) -> None:
        os.environ.pop("ABCRL_NO_NUMBA", None)
        if self.old is not None:
            os.environ["ABCRL_NO_NUMBA"] = self.old
        tickets.BULK_HEADS_FROM = self.old_bulk


def count_steps(sim, job, res) -> int:
    """The steps the job's engine took for these tickets, replayed (no early rejection)."""
    from abcrl.rollout import simulate
    from abcrl.seeding import Purpose, stream

    rows = np.repeat(res.theta, job.n_trj, axis=0)
    streams = [stream(job.seed, Purpose.TICKET, int(k)) for k in res.ticket]
    for rng in streams:  # the prior draw comes first on each stream
        job.prior.sample(rng, 1)
    if job.engine == "fast":
        ep = simulate_fast(
            sim, rows, job.policies, ticket_keys(streams), horizon=job.horizon, gamma=job.gamma
        )
    else:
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
    if not jit.compiled_available():
        sys.exit("this benchmark needs numba for the compiled kernels: pip install -e '.[fast]'")
    labels = [label for label, *_ in ENGINES]
    print(f"{'domain':14s}" + "".join(f"{label:>15s}" for label in labels), end="")
    print(f"{'scalar loop':>13s} {'numba/ref':>10s} {'numba/numpy':>12s} {'bulk/streams':>13s}")
    for name in ("mountain-car", "pendulum"):
        rates = engine_rates(name, args.tickets, args.repeats)
        med = {label: statistics.median(rates[label]) for label in labels}
        slow = scalar_rate(name, args.scalar_episodes * (10 if name == "pendulum" else 1))
        # ratios repeat by repeat (the same tickets, back to back), then their median
        vs_ref = statistics.median(
            a / b for a, b in zip(rates["fast (numba)"], rates["reference"], strict=True)
        )
        vs_np = statistics.median(
            a / b for a, b in zip(rates["fast (numba)"], rates["fast (numpy)"], strict=True)
        )
        vs_streams = statistics.median(
            a / b for a, b in zip(rates["fast (numba)"], rates["numba, streams"], strict=True)
        )
        print(f"{name:14s}" + "".join(f"{med[label]:15.3g}" for label in labels), end="")
        print(f"{slow:13.3g} {vs_ref:9.2f}× {vs_np:11.2f}× {vs_streams:12.2f}×")
    print(
        f"(blocks of {args.tickets} tickets × 100 episodes, median of {args.repeats}; targets "
        "for the fast engine compiled: mountain car ≥ 1e8, pendulum ≥ 1e7)"
    )


if __name__ == "__main__":
    main()
