"""A planner's plans with freed memory kept in the process (abcrl.heap) and without.

    python benchmarks/heap.py [--plans 3] [--idle 5]

Both sides are fresh processes on one core with one BLAS thread, and make the same
plans (mountain car at θ*, 2000 rollouts, seeds 1, 2, …): one warm-up plan, then
``--plans`` timed plans, each after ``--idle`` seconds idle, as a planner waits
between requests. The weights are checked identical. Only the allocator differs:
glibc's default (large blocks unmapped when freed) against abcrl.heap's.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from _common import header

CHILD = """
import json, os, sys, time
os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
from abcrl import envs
from abcrl.heap import keep_freed_memory
from abcrl.planning import plan
kept = keep_freed_memory() if sys.argv[1] == "keep" else False
sim = envs.make("mountain-car")
star = sim.theta_star_array()
plans, idle = int(sys.argv[2]), float(sys.argv[3])
plan(sim, star, n_rol=2000, horizon=459, seed=0)  # warm-up
seconds, weights = [], []
for seed in range(1, plans + 1):
    time.sleep(idle)
    t0 = time.perf_counter()
    res = plan(sim, star, n_rol=2000, horizon=459, seed=seed)
    seconds.append(time.perf_counter() - t0)
    weights.append(res.policy.weights.tolist())
print(json.dumps({"kept": kept, "seconds": seconds, "weights": weights}))
"""


def side(mode: str, plans: int, idle: float) -> dict:
    env = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    out = subprocess.run(
        [sys.executable, "-c", CHILD, mode, str(plans), str(idle)],
        check=True, capture_output=True, text=True, env={**os.environ, **env},
    )  # fmt: skip
    return json.loads(out.stdout)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--plans", type=int, default=3)
    p.add_argument("--idle", type=float, default=5.0)
    args = p.parse_args()
    header("plans after idle: freed memory kept (abcrl.heap) vs glibc's default")
    default, kept = side("default", args.plans, args.idle), side("keep", args.plans, args.idle)
    assert kept["kept"], "abcrl.heap did not take effect here (not glibc?)"
    assert default["weights"] == kept["weights"], "the plans differ"
    a, b = sum(default["seconds"]), sum(kept["seconds"])
    print(f"glibc default: {', '.join(f'{s:.2f}' for s in default['seconds'])} s")
    print(f"memory kept:   {', '.join(f'{s:.2f}' for s in kept['seconds'])} s")
    print(
        f"{args.plans} plans after {args.idle:g} s idle each, equal work (same plans, one core, "
        f"one warm-up plan each): {a:.2f} s vs {b:.2f} s, kept is {a / b:.2f}x faster"
    )


if __name__ == "__main__":
    main()
