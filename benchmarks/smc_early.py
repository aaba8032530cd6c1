"""ABC-SMC with and without early rejection in its generations: the same answer, the time.

Mountain car, N_dat 100, population 100, quantile 0.3, 6 generations, per
(engine, statistic): ``abc_smc`` on the job as ``solve`` builds it (early rejection
on: generations g ≥ 1 stop tickets at ε_g) and on the same job without it, in one
process on one core, alternating (off, on, off, on) so both sides see the same
machine; the fast engine's kernels loaded first. Printed: whether the answers are
identical (population, weights, generations, tickets simulated), each side's best
seconds, and their ratio.

    python benchmarks/smc_early.py [--seed 0]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

from _common import header, pin_to_one_core

pin_to_one_core()

import numpy as np  # noqa: E402

from abcrl import envs  # noqa: E402
from abcrl.kernels.engine import warm  # noqa: E402
from abcrl.sequential import SolveSettings, observe, ticket_job  # noqa: E402
from abcrl.smc import SmcSettings, abc_smc  # noqa: E402

CASES = (("reference", "utility"), ("fast", "utility"), ("fast", "features"))


def same(a, b) -> bool:
    return (
        np.array_equal(a.accepted.posterior.theta, b.accepted.posterior.theta)
        and np.array_equal(a.weights, b.weights)
        and a.generations == b.generations
        and a.accepted.tickets_simulated == b.accepted.tickets_simulated
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    header("ABC-SMC generations with and without early rejection, one core")
    warm()
    settings = SmcSettings(population=100, quantile=0.3, generations=6)
    cols = ("same", "off s", "on s", "off/on")
    print(f"{'engine':10s} {'statistic':10s} " + " ".join(f"{c:>7s}" for c in cols))
    for engine, statistic in CASES:
        sim = envs.make("mountain-car")
        st = SolveSettings(n_dat=100, seed=args.seed, statistic=statistic, engine=engine)
        data = observe(sim, st.n_dat, args.seed, horizon=st.horizon, gamma=st.gamma)
        job = ticket_job(sim, data, st)
        jobs = {"off": replace(job, early_rejection=None), "on": job}
        seconds, results = {"off": [], "on": []}, {}
        for label in ("off", "on", "off", "on"):
            t0 = time.perf_counter()
            results[label] = abc_smc(jobs[label], settings)
            seconds[label].append(time.perf_counter() - t0)
        off, on = min(seconds["off"]), min(seconds["on"])
        print(f"{engine:10s} {statistic:10s} {same(results['off'], results['on'])!s:>7s} "
              f"{off:7.2f} {on:7.2f} {off / on:6.2f}×", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
