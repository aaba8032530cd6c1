"""The planners in the true model: each one's realised value and seconds per plan.

Each planner plans in μ_θ* (the real environment's own parameters, so the
planner alone is judged) with plan seed s, and its policy is evaluated on 1000
real episodes with evaluation seed s. Seconds are one plan's wall time on one
core (BLAS on one thread, as the planners run); "ms/1k acts" is the policy's
time to choose actions for 1000 states. The grid's defaults were chosen on
seeds 1–3, FQI's on seeds 1–2; report others.

    python benchmarks/planners.py --env mountain-car --seeds 4 5 6 7 8
    python benchmarks/planners.py --env cartpole --seeds 4 5 --only cartpole

``cartpole`` is gymnasium's CartPole-v1 with θ its pole half-length (as
tests/data/cartpole.toml), judged on 100 episodes of 500 steps.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from abcrl import envs
from abcrl.fqi import FqiSettings
from abcrl.lspi import LspiSettings
from abcrl.planning import evaluate, plan_model
from abcrl.value_iteration import GridSettings

#: (label, plan_model keywords)
PLANNERS = [
    ("lspi 4x4, 2000 rollouts", {"planner": "lspi", "n_rol": 2000}),
    ("lspi 6x6, 2000 rollouts", {"planner": "lspi", "n_rol": 2000, "rbf": 6}),
    ("value-iteration 51^2 x 8", {"planner": "value-iteration", "cells": 51}),
    ("value-iteration 101^2 x 8 (default)", {"planner": "value-iteration", "cells": 101}),
    ("value-iteration 201^2 x 8", {"planner": "value-iteration", "cells": 201}),
    ("fqi 8 trees, 30000 samples", {"planner": "fqi", "n_rol": 2000, "trees": 8}),
    ("fqi 16 trees, 30000 samples (default)", {"planner": "fqi", "n_rol": 2000}),
    ("cartpole: lspi judging all 25 iterates", {"planner": "lspi", "n_rol": 2000, "all": 1}),
    ("cartpole: fqi (default)", {"planner": "fqi", "n_rol": 2000}),
]
CARTPOLE = {
    "params": ["length"], "low": [-2.4, -3.0, -0.21, -3.5], "high": [2.4, 3.0, 0.21, 3.5],
    "reward_range": [0.0, 1.0],
}  # fmt: skip


def one(sim, label: str, how: dict, seed: int) -> tuple[float, float, float]:
    lspi = LspiSettings(rbf_per_dim=how.get("rbf", 4), select_iterates=25 if how.get("all") else 2)
    grid = GridSettings(cells=how.get("cells", 101))
    fqi = FqiSettings(trees=how.get("trees", FqiSettings().trees))
    t0 = time.perf_counter()
    theta = np.array([0.5]) if sim.name.startswith("gymnasium") else sim.theta_star_array()
    res = plan_model(
        sim, theta, planner=how["planner"], n_rol=how.get("n_rol", 1),
        horizon=459, seed=seed, lspi=lspi, grid=grid, fqi=fqi,
    )  # fmt: skip
    seconds = time.perf_counter() - t0
    low, high = sim.state_bounds(theta)
    states = np.random.default_rng(seed).uniform(low, high, (1000, sim.state_dim))
    t0 = time.perf_counter()
    for _ in range(5):
        res.policy.act(states, np.zeros((1000, 0)))
    act_ms = (time.perf_counter() - t0) / 5 * 1e3
    episodes, horizon = (100, 500) if sim.name.startswith("gymnasium") else (1000, 1000)
    value = evaluate(sim, res.policy, episodes=episodes, horizon=horizon, gamma=0.99, seed=seed)
    return value, seconds, act_ms


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="mountain-car", choices=[*envs.names(), "cartpole"])
    p.add_argument("--seeds", type=int, nargs="+", default=[4, 5, 6, 7, 8])
    p.add_argument("--only", default="", help="the planners whose label starts so, e.g. fqi")
    args = p.parse_args()
    print("command: python " + " ".join(sys.argv), flush=True)
    if args.env == "cartpole":
        sim = envs.make("gymnasium:CartPole-v1", envs.Allow(("gymnasium",)), CARTPOLE)
    else:
        sim = envs.make(args.env)
    print(f"{args.env}, true model θ*, seeds {args.seeds}: realised value (1000 episodes)")
    print(f"{'planner':<38} {'per seed':<45} {'mean':>7} {'s/plan':>7} {'ms/1k acts':>10}")
    for label, how in PLANNERS:
        if args.only and not label.startswith(args.only):
            continue
        if label.startswith("cartpole") != (args.env == "cartpole"):
            continue
        vals, secs, acts = zip(*(one(sim, label, how, s) for s in args.seeds), strict=True)
        per = " ".join(f"{v:6.2f}" for v in vals)
        print(f"{label:<38} {per:<45} {np.mean(vals):7.2f} {np.mean(secs):7.2f} "
              f"{np.mean(acts):10.2f}", flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
