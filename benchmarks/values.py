"""ABC-LSPI and LSPI values over seeds, beside the paper's Fig. 3 (docs/algorithm.md#defaults).

Each run: N_dat random-policy episodes from the real environment, ABC-LSPI and
the LSPI baseline on them, both evaluated on 1000 real episodes (H 1000).
Runs are spread over the cores with spawned worker processes; every run is
``abcrl.sequential.solve`` with its own seed, so the figures do not depend on that.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

from _common import header

PAPER = {  # the paper's Fig. 3, read off: (ABC-LSPI, LSPI) by N_dat
    "mountain-car": {
        1: (-70.3, -75.5),
        2: (-64.3, -77.3),
        5: (-56.3, -70.4),
        10: (-57.2, -66.1),
        20: (-50.1, -59.4),
        50: (-49.9, -45.0),
        100: (-50.4, -41.0),
        200: (-45.3, -39.4),
        500: (-45.5, -38.3),
        1000: (-46.6, -38.1),
    },
    "pendulum": {
        1: (8.0, 7.4),
        2: (8.5, 7.5),
        5: (10.9, 9.4),
        10: (26.4, 11.5),
        20: (53.8, 15.4),
        50: (86.4, 24.7),
        100: (97.3, 33.9),
        200: (94.4, 37.8),
        500: (97.5, 43.3),
        1000: (96.4, 35.6),
    },
}


def one_run(env: str, n_dat: int, seed: int, stat: str, epsilon: float | None) -> dict:
    from dataclasses import replace

    from abcrl import envs
    from abcrl.sequential import SolveSettings, solve

    settings = SolveSettings(n_dat=n_dat, seed=seed, statistic=stat)
    if epsilon is not None:
        settings = replace(settings, abc=replace(settings.abc, epsilon=epsilon))
    r = solve(envs.make(env), settings)
    return {
        "env": env,
        "n_dat": n_dat,
        "seed": seed,
        "statistic": stat,
        "abc_lspi": r["values"]["abc_lspi"],
        "lspi": r["values"]["lspi"],
        "random": r["values"]["random"],
        "theta": r["accepted"]["theta"],
        "rounds": r["rounds"],
        "seconds": r["seconds"]["total"],
    }


def mean_ci(xs: list[float]) -> str:
    m = statistics.fmean(xs)
    half = 1.96 * statistics.stdev(xs) / math.sqrt(len(xs)) if len(xs) > 1 else float("nan")
    return f"{m:7.1f} ± {half:4.1f}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--ndat", default="10,100")
    p.add_argument("--env", default="pendulum,mountain-car")
    p.add_argument("--statistic", default="hoeffding,utility")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--epsilon", type=float, help="ε₀ (default: the paper's 0.01; ~1 for features)")
    args = p.parse_args()
    header(f"ABC-LSPI and LSPI values, {args.seeds} seeds per cell, Fig. 3 settings")
    grid = [
        (e, int(n), s, st, args.epsilon)
        for e in args.env.split(",")
        for st in args.statistic.split(",")
        for n in args.ndat.split(",")
        for s in range(args.seeds)
    ]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        rows = list(pool.map(one_run, *zip(*grid, strict=True)))
    print(f"{len(rows)} runs in {time.perf_counter() - t0:.0f} s on {args.workers} processes")
    print("values: mean ± 95 % normal CI half-width over seeds")
    print(
        f"{'env':13s} {'statistic':10s} {'N_dat':>5s} {'ABC-LSPI':>14s} {'paper':>7s} "
        f"{'LSPI':>14s} {'paper':>7s} {'random':>8s} {'rounds':>6s}"
    )
    for env in args.env.split(","):
        for stat in args.statistic.split(","):
            for n in map(int, args.ndat.split(",")):
                cell = [r for r in rows if (r["env"], r["statistic"], r["n_dat"]) == (env, stat, n)]
                pa, pl = PAPER[env].get(n, (float("nan"),) * 2)
                print(
                    f"{env:13s} {stat:10s} {n:5d} {mean_ci([r['abc_lspi'] for r in cell]):>14s} "
                    f"{pa:7.1f} {mean_ci([r['lspi'] for r in cell]):>14s} {pl:7.1f} "
                    f"{statistics.fmean(r['random'] for r in cell):8.1f} "
                    f"{statistics.fmean(r['rounds'] for r in cell):6.1f}"
                )
                if env == "mountain-car":
                    gap = statistics.fmean(abs(r["theta"][0] - 0.5) for r in cell)
                    print(
                        f"{'':30s} mean |x_max − 0.5| of accepted models: {gap:.3f} (prior: 0.125)"
                    )


if __name__ == "__main__":
    main()
