"""What the features statistic costs against utility, per engine, on the same job.

Mountain car (``--env``: or the pendulum), N_dat 100, the paper's N_sam, N_trj, H;
``utility`` at ε₀ = 0.01 and ``features`` at ε₀ = 1 (each its usual scale), early
rejection on (the default, on both engines for both statistics). In one
process on one core, the fast engine's kernels compiled and loaded first (a
sampler does that once, when it starts): per seed, engine and statistic, the
seconds to build the job from the log (for features: the pilot that sets the
summary's weights) and the seconds of ABC's sampler, with the tickets it drew.
``--feature-stride M`` gives ``features`` ψ at every M-th step (default ``auto``, as
``solve``'s: the stride the log shows costs little).

ABC's time depends on how many tickets a statistic needs as much as on what one
costs, so the figure that counts is the ratio of the seconds summed over the
seeds (a user's jobs); each seed's ratio and the per-ticket ratio are printed too.

    python benchmarks/statistic_cost.py --seeds 0 1 2 3 4 5 6 7 8 9 [--feature-stride 1]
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
from abcrl.auto_stride import AUTO, stride_setting  # noqa: E402
from abcrl.kernels.engine import warm  # noqa: E402
from abcrl.rejection import AbcSettings, abc_rl  # noqa: E402
from abcrl.sequential import SolveSettings, observe, ticket_job  # noqa: E402

EPSILON = {"utility": 0.01, "features": 1.0}


def timed(
    env: str, engine: str, stat: str, seed: int, ndat: int, stride: int, repeats: int
) -> dict[str, float]:
    """Seconds of the job's making and of its ABC, each the least of ``repeats`` runs of
    the same work (this VM's speed moves from second to second)."""
    sim = envs.make(env)
    settings = SolveSettings(
        n_dat=ndat, seed=seed, statistic=stat, engine=engine,
        abc=AbcSettings(epsilon=EPSILON[stat]),
        feature_stride=stride if stat == "features" else AUTO,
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
    stride = job.features.stride if job.features is not None else 1
    return {**best, "tickets": result.tickets_simulated, "stride": stride}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--env", choices=("mountain-car", "pendulum"), default="mountain-car")
    p.add_argument("--ndat", type=int, default=100)
    p.add_argument("--feature-stride", type=_stride, default=AUTO, metavar="M",
                   help="features' stride: auto (the default) or 1 … 1000")  # fmt: skip
    p.add_argument("--repeats", type=int, default=3, help="runs of each; the least counts")
    args = p.parse_args()
    header(f"ABC seconds of features against utility, reference and fast engines, one core, "
           f"{args.env}")  # fmt: skip
    warm()
    runs: dict[tuple[str, str], list[dict[str, float]]] = {}
    for seed in args.seeds:
        for engine in ("reference", "fast"):
            for stat in EPSILON:
                run = timed(args.env, engine, stat, seed, args.ndat, args.feature_stride,
                            args.repeats)  # fmt: skip
                runs.setdefault((engine, stat), []).append(run)
    print(f"{'engine':10s} {'statistic':10s} {'seed':>5s} {'stride':>6s} {'job s':>7s} "
          f"{'abc s':>7s} {'tickets':>8s} {'ms/ticket':>10s}")  # fmt: skip
    for (engine, stat), rs in runs.items():
        for seed, r in zip(args.seeds, rs, strict=True):
            per = 1e3 * r["abc"] / r["tickets"]
            print(f"{engine:10s} {stat:10s} {seed:5d} {r['stride']:6d} {r['job']:7.2f} "
                  f"{r['abc']:7.3f} {r['tickets']:8.0f} {per:10.3f}")  # fmt: skip
    total = {key: {k: sum(r[k] for r in rs) for k in ("job", "abc", "tickets")}
             for key, rs in runs.items()}  # fmt: skip
    for engine in ("reference", "fast"):
        u, f = total[engine, "utility"], total[engine, "features"]
        pairs = zip(runs[engine, "features"], runs[engine, "utility"], strict=True)
        each = [a["abc"] / b["abc"] for a, b in pairs]
        per = (f["abc"] / f["tickets"]) / (u["abc"] / u["tickets"])
        print(
            f"{engine}: features / utility, ABC summed over the seeds {f['abc'] / u['abc']:.2f}×, "
            f"job + ABC {(f['abc'] + f['job']) / (u['abc'] + u['job']):.2f}×, "
            f"median of the seeds' ratios {statistics.median(each):.2f}×, per ticket {per:.2f}×, "
            f"tickets {f['tickets']:.0f} / {u['tickets']:.0f}"
        )
    for stat in EPSILON:
        r, f = total["reference", stat], total["fast", stat]
        print(f"{stat}: reference / fast, ABC {r['abc'] / f['abc']:.2f}×")
    print(f"(seeds {args.seeds}, features' stride {args.feature_stride}; "
          "target: features ≤ 1.5× utility)")


def _stride(text: str) -> int:
    try:
        return stride_setting(text if text == "auto" else int(text))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


if __name__ == "__main__":
    main()
