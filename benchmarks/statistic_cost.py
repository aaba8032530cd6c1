"""What the features statistic costs against utility, per engine, on the same job.

Mountain car, N_dat 100, the paper's N_sam, N_trj, H; ``utility`` at ε₀ = 0.01 and
``features`` at ε₀ = 1 (each its usual scale), early rejection on (the default: the
reference engine has it for utility alone, the fast engine for both). In one
process on one core, the fast engine's kernels compiled and loaded first (a
sampler does that once, when it starts): per seed, engine and statistic, the
seconds to build the job from the log (for features: the pilot that sets the
summary's weights) and the seconds of ABC's sampler, with the tickets it drew.
``--feature-stride M`` gives ``features`` ψ at every M-th step (its default is 1).

    python benchmarks/statistic_cost.py --seeds 0 1 2 [--feature-stride 8] [--repeats 3]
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


def timed(
    engine: str, stat: str, seed: int, ndat: int, stride: int, repeats: int
) -> dict[str, float]:
    """Seconds of the job's making and of its ABC, each the least of ``repeats`` runs of
    the same work (this VM's speed moves from second to second)."""
    sim = envs.make("mountain-car")
    settings = SolveSettings(
        n_dat=ndat, seed=seed, statistic=stat, engine=engine,
        abc=AbcSettings(epsilon=EPSILON[stat]), feature_stride=stride if stat == "features" else 1,
    )
    data = observe(sim, ndat, seed, horizon=settings.horizon, gamma=settings.gamma)
    best = {"job": float("inf"), "abc": float("inf")}
    for _ in range(repeats):
        t0 = time.perf_counter()
        job = ticket_job(sim, data, settings)
        t1 = time.perf_counter()
        result = abc_rl(job, settings.abc)
        t2 = time.perf_counter()
        best = {"job": min(best["job"], t1 - t0), "abc": min(best["abc"], t2 - t1)}
    return {**best, "tickets": result.tickets_simulated}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--ndat", type=int, default=100)
    p.add_argument("--feature-stride", type=int, default=1, choices=range(1, 1001),
                   metavar="M", help="features' stride, 1 … 1000")  # fmt: skip
    p.add_argument("--repeats", type=int, default=3, help="runs of each; the least counts")
    args = p.parse_args()
    header("ABC seconds of features against utility, reference and fast engines, one core")
    warm()
    runs: dict[tuple[str, str], list[dict[str, float]]] = {}
    for seed in args.seeds:
        for engine in ("reference", "fast"):
            for stat in EPSILON:
                run = timed(engine, stat, seed, args.ndat, args.feature_stride, args.repeats)
                runs.setdefault((engine, stat), []).append(run)
    print(f"{'engine':10s} {'statistic':10s} {'job s':>7s} {'abc s':>7s} {'tickets':>8s}", end="")
    print(f" {'ms/ticket':>10s}")
    med = {}
    for (engine, stat), rs in runs.items():
        med[engine, stat] = m = {k: statistics.median(r[k] for r in rs) for k in rs[0]}
        m["per"] = per = statistics.median(1e3 * r["abc"] / r["tickets"] for r in rs)
        row = f"{engine:10s} {stat:10s} {m['job']:7.2f} {m['abc']:7.2f} {m['tickets']:8.0f}"
        print(f"{row} {per:10.3f}")
    for engine in ("reference", "fast"):
        u, f = med[engine, "utility"], med[engine, "features"]
        print(
            f"{engine}: features / utility, ABC {f['abc'] / u['abc']:.2f}×, "
            f"job + ABC {(f['abc'] + f['job']) / (u['abc'] + u['job']):.2f}×, "
            f"per ticket {f['per'] / u['per']:.2f}×"
        )
    for stat in EPSILON:
        r, f = med["reference", stat], med["fast", stat]
        print(f"{stat}: reference / fast, ABC {r['abc'] / f['abc']:.2f}×")
    print(f"(medians over seeds {args.seeds}, features' stride {args.feature_stride}; "
          "target: fast features ≤ 1.5× utility)")


if __name__ == "__main__":
    main()
