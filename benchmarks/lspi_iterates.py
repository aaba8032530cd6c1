"""Where the worst ABC-LSPI runs of an experiment lose: LSPI or the accepted model.

For the lowest-valued rows of an ``abcrl experiment offline`` runs.csv, this
replans each accepted θ with 1 … 25 LSPI iterations and prints every late
iterate's value in its own (accepted) model and in the real environment. A
2-cycle shows as alternating own-model values; a model error as a policy
worth ~100 in its own model and much less in the real one.

    python benchmarks/lspi_iterates.py docs/results/pendulum-lspi-select/runs.csv \
        --statistic utility --ndat 100 --worst 6
"""

from __future__ import annotations

import argparse
import csv
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
from _common import header

from abcrl import envs
from abcrl.planning import evaluate, plan
from abcrl.rollout import episodes_in_model
from abcrl.seeding import Purpose, stream
from abcrl.sequential import SolveSettings


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs_csv", type=Path)
    ap.add_argument("--statistic", default="utility")
    ap.add_argument("--ndat", type=int, default=100)
    ap.add_argument("--worst", type=int, default=6)
    ap.add_argument("--last", type=int, default=6, help="iterates shown per run")
    args = ap.parse_args()
    header("LSPI iterates of the worst runs")

    with args.runs_csv.open() as f:
        rows = [
            r
            for r in csv.DictReader(f)
            if r["statistic"] == args.statistic and int(r["n_dat"]) == args.ndat
        ]
    rows.sort(key=lambda r: float(r["abc_lspi"]))
    for r in rows[: args.worst]:
        sim = envs.make(r["env"])
        seed, theta = int(r["seed"]), np.array(json.loads(r["theta"]))
        s = SolveSettings(n_dat=args.ndat, seed=seed, statistic=args.statistic)
        print(
            f"run {r['run']}: value {float(r['abc_lspi']):.1f}, θ = {np.round(theta, 3).tolist()}"
        )
        for k in range(26 - args.last, 26):
            lspi = replace(s.lspi, max_iterations=k, select_episodes=0)
            res = plan(sim, theta, n_rol=s.n_rol, horizon=s.horizon, seed=seed, settings=lspi)
            own = episodes_in_model(
                sim,
                theta,
                100,
                res.policy,
                stream(seed, Purpose.PLAN, 1),
                horizon=s.horizon,
                gamma=s.gamma,
            ).utility.mean()
            real = evaluate(sim, res.policy, episodes=200, horizon=1000, gamma=s.gamma, seed=seed)
            print(f"  iterate {k:2d}: own model {own:6.1f}   real {real:6.1f}")


if __name__ == "__main__":
    main()
