"""Wall time of ``abcrl solve`` at the paper's Fig. 3 settings, one core.

N_sam 10³, ε 10⁻², N_trj 10², N_rol 2·10³, evaluation 10³ episodes × H 1000,
N_dat 100. Each run is a fresh ``abcrl solve --json`` process pinned to one
core with one BLAS thread; the wall time includes interpreter start-up. The
paper reports 20–40 s CPU per ABC-LSPI run (C++, 2013 hardware): ABC and
planning in the accepted model, beside 0.05–30 s for the LSPI baseline, so
the like-for-like figure is our ABC + planning time (``abc+plan``). The
ratios use the paper's lower end, 20 s; the whole ``solve`` (baseline, three
1000-episode evaluations and start-up included) is shown against it too.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

from _common import header


def run_once(env: str, seed: int, stat: str, ndat: int) -> tuple[float, dict]:
    cmd = [
        sys.executable,
        "-m",
        "abcrl",
        "solve",
        "--env",
        env,
        "--ndat",
        str(ndat),
        "--seed",
        str(seed),
        "--statistic",
        stat,
        "--json",
    ]
    child_env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    core = min(os.sched_getaffinity(0))
    t0 = time.perf_counter()
    out = subprocess.run(
        cmd,
        capture_output=True,
        text=True,
        check=True,
        env=child_env,
        preexec_fn=lambda: os.sched_setaffinity(0, {core}),
    )
    return time.perf_counter() - t0, json.loads(out.stdout)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--ndat", type=int, default=100)
    args = p.parse_args()
    header(f"abcrl solve wall time, Fig. 3 settings, N_dat = {args.ndat}, one core")
    print(
        f"{'env':13s} {'statistic':10s} {'wall s (median)':>16s} {'max':>6s} "
        f"{'abc':>6s} {'plan':>6s} {'lspi':>6s} {'eval':>6s} {'abc+plan':>9s} "
        f"{'abc+plan vs 20 s':>17s} {'wall vs 20 s':>13s}"
    )
    for env in ("pendulum", "mountain-car"):
        for stat in ("hoeffding", "utility"):
            walls, parts = [], []
            for seed in range(args.seeds):
                wall, result = run_once(env, seed, stat, args.ndat)
                walls.append(wall)
                parts.append(result["seconds"])
            med = {k: statistics.median(s[k] for s in parts) for k in parts[0]}
            run = statistics.median(s["abc"] + s["planning"] for s in parts)
            w = statistics.median(walls)
            print(
                f"{env:13s} {stat:10s} {w:16.2f} {max(walls):6.2f} {med['abc']:6.2f} "
                f"{med['planning']:6.2f} {med['lspi']:6.2f} {med['evaluation']:6.2f} "
                f"{run:9.2f} {20.0 / run:16.1f}× {20.0 / w:12.1f}×"
            )
    print("(target: ≤ 5 s each on one core)")


if __name__ == "__main__":
    main()
