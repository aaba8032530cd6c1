"""What the features statistic costs against utility, per engine, on the same job.

Mountain car, N_dat 100, the paper's N_sam, N_trj, H; ``utility`` at ε₀ = 0.01 and
``features`` at ε₀ = 1 (each its usual scale), early rejection on (the default: the
reference engine has it for utility alone, the fast engine for both). In one
process on one core, the fast engine's kernels compiled and loaded first (a
sampler does that once, when it starts): per seed, engine and statistic, the
seconds to build the job from the log (for features: the pilot that sets the
summary's weights) and the seconds of ABC's sampler, with the tickets it drew.

    python benchmarks/statistic_cost.py --seeds 0 1 2
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

from _common import header, pin_to_one_core

pin_to_one_core()
os.environ.pop("ABCRL_NO_NUMBA", None)

from abcrl import envs  # noqa: E402
from abcrl.kernels.engine import warm  # noqa: E402
from abcrl.rejection import AbcSettings, abc_rl  # noqa: E402
from abcrl.sequential import SolveSettings, observe, ticket_job  # noqa: E402

EPSILON = {"utility": 0.01, "features": 1.0}


def timed(engine: str, stat: str, seed: int, ndat: int) -> dict[str, float]:
    sim = envs.make("mountain-car")
    settings = SolveSettings(
        n_dat=ndat, seed=seed, statistic=stat, engine=engine, abc=AbcSettings(epsilon=EPSILON[stat])
    )
    data = observe(sim, ndat, seed, horizon=settings.horizon, gamma=settings.gamma)
    t0 = time.perf_counter()
    job = ticket_job(sim, data, settings)
    t1 = time.perf_counter()
    result = abc_rl(job, settings.abc)
    t2 = time.perf_counter()
    return {"job": t1 - t0, "abc": t2 - t1, "tickets": result.tickets_simulated}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--ndat", type=int, default=100)
    args = p.parse_args()
    header("ABC seconds of features against utility, reference and fast engines, one core")
    warm()
    runs: dict[tuple[str, str], list[dict[str, float]]] = {}
    for seed in args.seeds:
        for engine in ("reference", "fast"):
            for stat in EPSILON:
                runs.setdefault((engine, stat), []).append(timed(engine, stat, seed, args.ndat))
    print(f"{'engine':10s} {'statistic':10s} {'job s':>7s} {'abc s':>7s} {'tickets':>8s}", end="")
    print(f" {'ms/ticket':>10s}")
    med = {}
    for (engine, stat), rs in runs.items():
        med[engine, stat] = m = {k: statistics.median(r[k] for r in rs) for k in rs[0]}
        per = statistics.median(1e3 * r["abc"] / r["tickets"] for r in rs)
        row = f"{engine:10s} {stat:10s} {m['job']:7.2f} {m['abc']:7.2f} {m['tickets']:8.0f}"
        print(f"{row} {per:10.3f}")
    for engine in ("reference", "fast"):
        u, f = med[engine, "utility"], med[engine, "features"]
        print(
            f"{engine}: features / utility, ABC {f['abc'] / u['abc']:.2f}×, "
            f"job + ABC {(f['abc'] + f['job']) / (u['abc'] + u['job']):.2f}×"
        )
    for stat in EPSILON:
        r, f = med["reference", stat], med["fast", stat]
        print(f"{stat}: reference / fast, ABC {r['abc'] / f['abc']:.2f}×")
    print(f"(medians over seeds {args.seeds}; target: fast features ≤ 1.5× utility)")


if __name__ == "__main__":
    main()
