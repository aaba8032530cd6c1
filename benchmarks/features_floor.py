"""What the features statistic would cost with free exponentials: the floor of `features`
against `utility` while ψ is taken at every step.

    python benchmarks/features_floor.py [--tickets 250] [--repeats 5]

Mountain car, N_dat 100, the fast engine compiled, early rejection off (every ticket to
the end), the same tickets for both statistics, one core. Each variant runs in a fresh
process with its own numba cache folder, its kernel formula replaced before the first
compile:

- ``shipped``: the kernels as they are;
- ``no exponentials``: each Gaussian factor exp(−½z²) replaced by z (all 16 sums of
  products kept): what the features would cost if the exponentials were free;
- ``4 of 16 sums``: the factors as shipped, only 4 of the 16 sums of products.

The variants' numbers are not the statistic's (they are timing probes only).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile

from _common import header

CHILD = r"""
import json, os, sys, time
os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
variant, tickets, repeats = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
from abcrl.kernels import features, mountain_car
from abcrl.kernels.jit import inline, select
if variant == "no exponentials":
    @inline
    def gaussian(s, centre, inv_beta):
        return (s - centre) * inv_beta
    features.gaussian = gaussian
elif variant == "4 of 16 sums":
    @inline
    def accumulate_block(sums, x0, x1, live, weight, centres, inv_beta, f0, f1, b0, n):
        k = centres.shape[1]
        for a in range(k):
            c0, c1 = centres[0, a], centres[1, a]
            for i in range(n):
                f0[a, i] = features.gaussian(x0[i], c0, inv_beta[0])
                f1[a, i] = features.gaussian(x1[i], c1, inv_beta[1])
        for a in range(k):
            s = sums[1 + a, b0 : b0 + n]
            fa, fb = f0[a], f1[a]
            for i in range(n):
                s[i] += select(live[i], weight * (fa[i] * fb[i]), 0.0)
    mountain_car.accumulate_block = accumulate_block
from abcrl import envs
from abcrl.rejection import AbcSettings
from abcrl.sequential import SolveSettings, observe, ticket_job
from abcrl.tickets import compute_tickets
sim = envs.make("mountain-car")
jobs = {}
for stat, eps in (("utility", 0.01), ("features", 1.0)):
    s = SolveSettings(n_dat=100, seed=0, statistic=stat, engine="fast",
                      abc=AbcSettings(epsilon=eps, early_rejection=False))
    data = observe(sim, 100, 0, horizon=s.horizon, gamma=s.gamma)
    jobs[stat] = ticket_job(sim, data, s)
    compute_tickets(jobs[stat], 0, 125)  # compiles, warms
best = {k: float("inf") for k in jobs}
for _ in range(repeats):
    for k, job in jobs.items():
        t = time.perf_counter()
        compute_tickets(job, 1000, 1000 + tickets)
        best[k] = min(best[k], time.perf_counter() - t)
print(json.dumps({k: v / tickets * 1e3 for k, v in best.items()}))
"""

VARIANTS = ("shipped", "no exponentials", "4 of 16 sums")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tickets", type=int, default=250)
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    header("features against utility per ticket, shipped kernels and two timing probes")
    print(f"{'kernel':18s} {'utility ms/ticket':>18s} {'features ms/ticket':>19s} {'ratio':>7s}")
    for variant in VARIANTS:
        with tempfile.TemporaryDirectory() as cache:
            env = {"NUMBA_CACHE_DIR": cache, "OPENBLAS_NUM_THREADS": "1", "PATH": ""}
            out = subprocess.run(
                [sys.executable, "-c", CHILD, variant, str(args.tickets), str(args.repeats)],
                capture_output=True, text=True, env=env, check=True,
            )  # fmt: skip
        ms = json.loads(out.stdout.strip().splitlines()[-1])
        ratio = ms["features"] / ms["utility"]
        print(f"{variant:18s} {ms['utility']:18.3f} {ms['features']:19.3f} {ratio:6.2f}×")
    print("(same tickets, early rejection off, one core; target for the shipped kernels with "
          "early rejection on: ≤ 1.5×, benchmarks/statistic_cost.py)")  # fmt: skip


if __name__ == "__main__":
    main()
