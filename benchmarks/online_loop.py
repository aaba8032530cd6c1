"""The online loop's targets (docs/results.md#online): posterior RMSE and value per round.

    python benchmarks/online_loop.py --env mountain-car --seeds 0-19 [--statistic ends]
        [--nearest | --epsilon 0.5] [--nsam 2000] [--rounds 10] [--episodes 10] [--ndat 10]
        [--ntrj 100]

Runs abcrl.online_loop.OnlineLoop in this process (the cluster gives the same rounds:
tests/test_online.py) and prints, per seed, round 10's posterior RMSE
√(sd² + (mean − θ*)²) of each parameter, the deployed policy's value and LSPI's
on the same log, then the means over seeds. Also, with --offline-policy-episodes N,
the offline target: N episodes of a goal-reaching linear-greedy policy (LSPI
planned in θ*: the user's own controller, not inference) at ε = 0.1.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time

import numpy as np
from _common import seed_range

from abcrl import envs
from abcrl.online_loop import OnlineLoop, OnlineSettings
from abcrl.planning import plan
from abcrl.policies import EpsilonGreedyPolicy
from abcrl.rejection import AbcSettings, abc_rl
from abcrl.sequential import SolveSettings, observe, ticket_job


def rmse(theta: np.ndarray, star: np.ndarray) -> np.ndarray:
    return np.sqrt(theta.std(axis=0) ** 2 + (theta.mean(axis=0) - star) ** 2)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--env", default="mountain-car")
    p.add_argument("--seeds", type=seed_range, default=seed_range("0-4"))
    p.add_argument("--statistic", default="ends")
    p.add_argument("--epsilon", type=float, default=0.5)
    p.add_argument("--nearest", action="store_true", help="the nearest rule instead of ε levels")
    p.add_argument("--deploy", default="best", choices=("best", "planned"))
    p.add_argument("--nsam", type=int, default=2000)
    p.add_argument("--accept", type=int, default=20)
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--ndat", type=int, default=10)
    p.add_argument("--ntrj", type=int, default=100)
    p.add_argument("--offline-policy-episodes", type=int, default=0)
    args = p.parse_args()
    print("command:", shlex.join([sys.executable, *sys.argv]), flush=True)
    sim = envs.make(args.env)
    star = sim.theta_star_array()
    abc = AbcSettings(n_sam=args.nsam, epsilon=args.epsilon, accept=args.accept,
                      nearest=args.nearest,
                      early_rejection=args.statistic not in ("features", "ends"))  # fmt: skip
    if args.offline_policy_episodes:
        offline(sim, args, abc, star)
        return
    finals = []
    for seed in args.seeds:
        st = SolveSettings(n_dat=args.ndat, seed=seed, statistic=args.statistic, abc=abc,
                           n_trj=args.ntrj)  # fmt: skip
        on = OnlineSettings(rounds=args.rounds, episodes=args.episodes, deploy=args.deploy)
        loop = OnlineLoop(sim, st, on)
        t0 = time.perf_counter()
        while not loop.done:
            r = loop.step()
            post = np.asarray(loop.results[-1]["posterior"]["theta"])
            err = rmse(post, star)
            print(f"seed {seed} round {r['round']:2d}: n {post.shape[0]:2d} ε {r['epsilon']:<6.3g} "
                  f"{sim.param_names[0]} rmse {err[0]:.3f}  value {r['value']:8.2f} "
                  f"({r['deployed']:8s}) planned {r['planned']:8.2f} lspi {r['lspi']:8.2f} "
                  f"realised {r['realised']:8.2f}  {r['seconds']:.1f} s", flush=True)  # fmt: skip
        finals.append((err[0], r["value"], r["lspi"], (time.perf_counter() - t0) / args.rounds))
    f = np.array(finals)
    print(f"\nround {args.rounds} over {len(f)} seeds: {sim.param_names[0]} RMSE mean "
          f"{f[:, 0].mean():.3f} (median {np.median(f[:, 0]):.3f}); value {f[:, 1].mean():.2f}; "
          f"LSPI on the loop's log {f[:, 2].mean():.2f}; seconds per round "
          f"{f[:, 3].mean():.1f} (one process)")  # fmt: skip


def offline(sim, args, abc: AbcSettings, star: np.ndarray) -> None:
    base = SolveSettings()
    controller = plan(sim, star, n_rol=2000, horizon=base.horizon, seed=7).policy
    logged = EpsilonGreedyPolicy(controller, 0.1)
    errs = []
    for seed in args.seeds:
        st = SolveSettings(n_dat=args.offline_policy_episodes, seed=seed,
                           statistic=args.statistic, abc=abc)  # fmt: skip
        data = observe(sim, st.n_dat, 1000 + seed, horizon=st.horizon, gamma=st.gamma,
                       policy=logged)  # fmt: skip
        res = abc_rl(ticket_job(sim, data, st), abc)
        err = rmse(res.posterior.theta, star)
        errs.append(err[0])
        print(f"seed {seed}: kept {len(res.posterior)} at ε {res.epsilon:g}: "
              f"{sim.param_names[0]} RMSE {err[0]:.3f}", flush=True)  # fmt: skip
    print(f"\nover {len(errs)} seeds: {sim.param_names[0]} RMSE mean {np.mean(errs):.3f}, "
          f"max {np.max(errs):.3f}")


if __name__ == "__main__":
    main()
