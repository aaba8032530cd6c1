"""What the features statistic costs against utility, per engine, on the same job.

Mountain car, N_dat 100, the paper's N_sam, N_trj, H; ``utility`` at ε₀ = 0.01 and
``features`` at ε₀ = 1 (each its usual scale), early rejection on (the default: the
reference engine has it for utility alone, the fast engine for both). Each
``abcrl solve --json`` is a fresh process pinned to one core; the figures are the
result's own seconds: ``abc`` (the sampler) and ``data`` (drawing the log and, for
features, the pilot that sets the summary's weights). Both engines and statistics
run on the same seeds, one after another, each ``fast`` run with numba's kernels
already compiled (a warm-up run first).

    python benchmarks/statistic_cost.py --seeds 0 1 2
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

from _common import header

JOBS = {"utility": ["--statistic", "utility"], "features": ["--epsilon", "1"]}


def seconds(engine: str, stat: str, seed: int, ndat: int) -> dict[str, float]:
    cmd = [sys.executable, "-m", "abcrl", "solve", "--env", "mountain-car", "--json"]
    cmd += ["--ndat", str(ndat), "--seed", str(seed), "--engine", engine, *JOBS[stat]]
    cmd += ["--eval-episodes", "10"]  # evaluation is not what is measured
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    env.pop("ABCRL_NO_NUMBA", None)
    core = min(os.sched_getaffinity(0))
    out = subprocess.run(
        cmd,
        capture_output=True,
        text=True,
        check=True,
        env=env,
        preexec_fn=lambda: os.sched_setaffinity(0, {core}),
    )
    result = json.loads(out.stdout)
    return {**result["seconds"], "tickets": result["tickets_simulated"]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--ndat", type=int, default=100)
    args = p.parse_args()
    header("ABC seconds of features against utility, reference and fast engines, one core")
    seconds("fast", "features", 0, 5)  # numba compiles (or loads) its kernels
    runs: dict[tuple[str, str], list[dict[str, float]]] = {}
    for seed in args.seeds:
        for engine in ("reference", "fast"):
            for stat in JOBS:
                runs.setdefault((engine, stat), []).append(seconds(engine, stat, seed, args.ndat))
    print(f"{'engine':10s} {'statistic':10s} {'abc s':>7s} {'data s':>7s} {'tickets':>8s}")
    med = {}
    for (engine, stat), rs in runs.items():
        med[engine, stat] = {k: statistics.median(r[k] for r in rs) for k in ("abc", "data")}
        tickets = statistics.median(r["tickets"] for r in rs)
        m = med[engine, stat]
        print(f"{engine:10s} {stat:10s} {m['abc']:7.2f} {m['data']:7.2f} {tickets:8.0f}")
    for engine in ("reference", "fast"):
        u, f = med[engine, "utility"], med[engine, "features"]
        print(
            f"{engine}: features / utility, ABC {f['abc'] / u['abc']:.2f}×, "
            f"ABC + data {(f['abc'] + f['data']) / (u['abc'] + u['data']):.2f}×"
        )
    for stat in JOBS:
        r, f = med["reference", stat], med["fast", stat]
        print(f"{stat}: reference / fast, ABC {r['abc'] / f['abc']:.2f}×")
    print(f"(medians over seeds {args.seeds}; target: fast features ≤ 1.5× utility)")


if __name__ == "__main__":
    main()
