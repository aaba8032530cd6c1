"""Does the ABC posterior concentrate on θ* as N_dat grows? (ABC only, no planning.)

For each N_dat and seed: observe N_dat random-policy episodes in the real
system (the simulator at θ*), run ABC-RL with ``--accept K``, and report the
accepted θ's mean |θ − θ*| and spread, against a prior draw's. Run it on a
gymnasium constant to see which constants the mean-utility statistic can see:

    python benchmarks/posterior_concentration.py --simulator gymnasium:CartPole-v1 \
        --param length --ndat 10 100 1000 --seeds 5
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _common import header

from abcrl.envs import Allow, make
from abcrl.rejection import AbcSettings, abc_rl
from abcrl.sequential import SolveSettings, observe, ticket_job

CARTPOLE_BOUNDS = {"low": [-2.4, -3.0, -0.21, -3.5], "high": [2.4, 3.0, 0.21, 3.5]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--simulator", default="gymnasium:CartPole-v1")
    ap.add_argument("--param", action="append", help="θ attribute(s) of a gymnasium simulator")
    ap.add_argument("--ndat", type=int, nargs="+", default=[10, 100, 1000])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--ntrj", type=int, default=100)
    ap.add_argument("--nsam", type=int, default=200)
    ap.add_argument("--epsilon", type=float, default=0.05)
    ap.add_argument("--accept", type=int, default=20)
    ap.add_argument("--statistic", default="utility")
    args = ap.parse_args()
    header("posterior concentration")

    config = None
    if args.simulator.startswith("gymnasium:"):
        config = {"params": args.param or ["length"], "reward_range": [0.0, 1.0]}
        config.update(CARTPOLE_BOUNDS if "CartPole" in args.simulator else {})
    sim = make(args.simulator, Allow(("gymnasium",)), config)
    star = np.array(sim.theta_star)
    prior = sim.default_prior()
    draws = prior.sample(np.random.default_rng(0), 20000)
    prior_err = np.abs(draws - star).mean(axis=0)
    print(f"simulator {sim.name}, θ = {', '.join(sim.param_names)}, θ* = {star.tolist()}")
    print(f"statistic {args.statistic}, N_trj {args.ntrj}, N_sam {args.nsam}, "
          f"ε₀ {args.epsilon}, K {args.accept}")  # fmt: skip
    print(f"prior: mean |θ − θ*| = {np.round(prior_err, 4).tolist()}, "
          f"sd = {np.round(draws.std(axis=0), 4).tolist()}")  # fmt: skip
    print()
    print("N_dat | mean |θ−θ*| over seeds (per parameter) | mean posterior sd | rounds | seconds")
    for n_dat in args.ndat:
        errs, sds, rounds, secs = [], [], [], []
        for seed in range(1, args.seeds + 1):
            settings = SolveSettings(
                n_dat=n_dat,
                n_trj=args.ntrj,
                statistic=args.statistic,
                seed=seed,
                abc=AbcSettings(n_sam=args.nsam, epsilon=args.epsilon, accept=args.accept),
            )
            t0 = time.perf_counter()
            data = observe(sim, n_dat, seed, horizon=settings.horizon, gamma=settings.gamma)
            job = ticket_job(sim, data, settings, prior)
            res = abc_rl(job, settings.abc)
            secs.append(time.perf_counter() - t0)
            theta = res.posterior.theta
            errs.append(np.abs(theta - star).mean(axis=0))
            sds.append(theta.std(axis=0))
            rounds.append(res.rounds)
        err, sd = np.mean(errs, axis=0), np.mean(sds, axis=0)
        per_seed = np.round(np.ravel(errs), 3).tolist()
        print(f"{n_dat:5d} | {np.round(err, 4).tolist()} (seeds {per_seed}) "
              f"| {np.round(sd, 4).tolist()} | {np.mean(rounds):.1f} "
              f"| {np.mean(secs):.1f}")  # fmt: skip


if __name__ == "__main__":
    main()
