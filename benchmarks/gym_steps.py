"""Env-steps/s of a gymnasium environment through the adapter: vectorised vs row by row.

Both sides run the same episodes (equal work): the same rows (100 θ × 20
episodes, as a batch of ABC tickets), the same random policy, and start states
drawn by the engine uniformly in ±0.05 (CartPole's own reset distribution), so
the two modes' episodes are step for step the same (checked). Each side is
warmed by one run first and timed as the best of ``--repeats``. One core. The
built-in domains are printed beside them for scale (their own episodes: not
equal work).

Then the CartPole job of docs/gymnasium.md (``tests/data/cartpole.toml``):
``abcrl.solve`` in this process, vectorised and row by row, each after the same
small warm-up solve; seconds per solve and the ratio.

    python benchmarks/gym_steps.py
"""

from __future__ import annotations

import argparse
import time
import tomllib
from pathlib import Path

import numpy as np
from _common import header, pin_to_one_core

from abcrl import envs
from abcrl.policies import RandomPolicy
from abcrl.rollout import simulate
from abcrl.seeding import Purpose, stream

#: The state box is CartPole's own reset range, so the engine's uniform starts are
#: distributed as gymnasium's resets are, and both modes run the same episodes.
JOB = Path(__file__).resolve().parents[1] / "tests" / "data" / "cartpole.toml"
CARTPOLE = {"params": ["length"], "low": [-0.05] * 4, "high": [0.05] * 4}


def run(sim, theta: np.ndarray, groups: int, repeats: int) -> tuple[float, np.ndarray]:
    """Best env-steps/s over ``repeats`` runs after one warm-up run, and the lengths."""

    def once():
        streams = [stream(0, Purpose.TICKET, k) for k in range(groups)]
        return simulate(sim, theta, RandomPolicy(sim.n_actions), streams, horizon=500,
                        gamma=0.99, start="uniform")  # fmt: skip

    once()
    best, lengths = 0.0, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        ep = once()
        best = max(best, float(ep.length.sum()) / (time.perf_counter() - t0))
        lengths = ep.length
    return best, lengths


def solve_times() -> None:
    """Seconds of ``abcrl.solve(tests/data/cartpole.toml)`` in both modes (same job)."""
    import abcrl

    table = tomllib.loads(JOB.read_text())["gymnasium"]
    seconds, values = {}, {}
    for mode, vector in (("row by row", False), ("vectorised", True)):
        gym = {**table, "vector": vector}
        abcrl.solve(JOB, gymnasium=gym, n_sam=20, eval_episodes=5)  # the same warm-up
        t0 = time.perf_counter()
        result = abcrl.solve(JOB, gymnasium=gym)
        seconds[mode] = time.perf_counter() - t0
        values[mode] = result.values["abc_lspi"]
    for mode, t in seconds.items():
        print(f"solve {JOB.name}, {mode:12s} {t:6.1f} s   ABC-LSPI {values[mode]:.1f}")
    print(f"solve: {seconds['row by row'] / seconds['vectorised']:.1f}× faster vectorised")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tickets", type=int, default=100)
    ap.add_argument("--episodes", type=int, default=20, help="rows per ticket")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-solve", action="store_true", help="skip the solve timings")
    args = ap.parse_args()
    pin_to_one_core()
    header("env-steps/s: gymnasium CartPole-v1 through the adapter, random policy, one core")
    rng = np.random.default_rng(1)
    theta = np.repeat(rng.uniform(0.25, 0.75, (args.tickets, 1)), args.episodes, axis=0)
    rows = envs.make("gymnasium:CartPole-v1", config={**CARTPOLE, "vector": False})
    vector = envs.make("gymnasium:CartPole-v1", config=CARTPOLE)
    print(f"rows: {args.tickets} θ × {args.episodes} episodes; {vector.stepping}")
    slow, a = run(rows, theta, args.tickets, max(1, args.repeats // 2))
    fast, b = run(vector, theta, args.tickets, args.repeats)
    assert np.array_equal(a, b), "the two modes' episodes differ"
    print(f"{'row by row (vector = false)':32s} {slow:10.3g} steps/s")
    print(
        f"{'vectorised (the default)':32s} {fast:10.3g} steps/s   {fast / slow:5.1f}× (equal work)"
    )
    if not args.no_solve:
        solve_times()
    print("built-in domains, their own episodes (for scale, not equal work):")
    for name in ("pendulum", "mountain-car"):
        sim = envs.make(name)
        th = np.repeat(sim.theta_star_array()[None], theta.shape[0], axis=0)
        r, _ = run(sim, th, args.tickets, args.repeats)
        print(f"  {name:30s} {r:10.3g} steps/s")


if __name__ == "__main__":
    main()
