"""Planning over the posterior: which way of using K posterior models plans best.

For each seed, one ABC run (the job's settings, ``--accept K``) gives a posterior
sample; on the same sample this plans

- ``first``: in the accepted model alone (K = 1, the paper's Thompson step);
- ``robust``: in each of the first K models, keeping the plan with the best mean
  value across them (each plan judged on 100 episodes in each model);
- ``pooled``: once, in the K models pooled (what ``--plan-models K`` does: value
  iteration averages their successors, LSPI shares its rollouts among them);

and evaluates each plan on the real environment (1000 episodes). Same ABC draws,
same planner settings on every side; seconds are the planning's alone.

    python benchmarks/plan_models.py --env mountain-car --ndat 1000 --seeds 0-29
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from dataclasses import replace

import numpy as np
from _common import seed_range

from abcrl import envs
from abcrl.planning import evaluate
from abcrl.rejection import AbcSettings, abc_rl
from abcrl.rollout import simulate
from abcrl.seeding import Purpose, stream
from abcrl.sequential import SolveSettings, observe, plan_locally, plan_posterior, ticket_job


def robust(sim, thetas, st):
    """Plan in each model; keep the plan with the best mean over 100 episodes in each."""
    plans = [plan_locally(sim, th, st) for th in thetas]
    rows = np.repeat(thetas, 100, axis=0)

    def judged(policy) -> float:  # fresh streams per plan: common random numbers
        rngs = [stream(st.seed, Purpose.PLAN, 3, i) for i in range(len(thetas))]
        return simulate(sim, rows, policy, rngs, horizon=st.horizon, gamma=st.gamma).utility.mean()

    means = [judged(p.policy) for p in plans]
    return plans[int(np.argmax(means))]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="mountain-car", choices=envs.names())
    p.add_argument("--ndat", type=int, default=1000)
    p.add_argument("--statistic", default="features")
    p.add_argument("--epsilon", type=float, default=1.0)
    p.add_argument("--k", type=int, default=5)
    p.add_argument("--nearest", type=int, metavar="N", help="the nearest rule, N of --nsam")
    p.add_argument("--nsam", type=int, default=1000)
    p.add_argument("--planner", default="value-iteration")
    p.add_argument("--seeds", type=seed_range, default=seed_range("0-9"))
    args = p.parse_args()
    print("command: python " + " ".join(sys.argv), flush=True)
    warnings.simplefilter("ignore")
    sim = envs.make(args.env)
    base = SolveSettings(
        n_dat=args.ndat, statistic=args.statistic, planner=args.planner, plan_models=args.k,
        abc=AbcSettings(
            n_sam=args.nsam, epsilon=args.epsilon, nearest=args.nearest is not None,
            accept=args.nearest or args.k,
        ),
    )  # fmt: skip
    ev = {"episodes": 1000, "horizon": 1000, "gamma": base.gamma}
    values: dict[str, list[float]] = {"first": [], "robust": [], "pooled": []}
    seconds: dict[str, float] = dict.fromkeys(values, 0.0)
    print(f"{'seed':>5} {'kept':>4} " + " ".join(f"{m:>8}" for m in values))
    for seed in args.seeds:
        st = replace(base, seed=seed)
        data = observe(sim, st.n_dat, seed, horizon=st.horizon, gamma=st.gamma)
        accepted = abc_rl(ticket_job(sim, data, st), st.abc)
        kept = len(accepted.posterior.ticket)
        t0 = time.perf_counter()
        first = plan_locally(sim, accepted.theta, st)
        t1 = time.perf_counter()
        kept_robust = robust(sim, accepted.posterior.theta[: args.k], st)
        t2 = time.perf_counter()
        pooled, _ = plan_posterior(sim, accepted, st, plan_locally)
        t3 = time.perf_counter()
        for name, plan, dt in (("first", first, t1 - t0), ("robust", kept_robust, t2 - t1),
                               ("pooled", pooled, t3 - t2)):  # fmt: skip
            values[name].append(evaluate(sim, plan.policy, seed=seed, **ev))
            seconds[name] += dt
        print(f"{seed:5d} {kept:4d} " + " ".join(f"{v[-1]:8.2f}" for v in values.values()),
              flush=True)  # fmt: skip
    n = len(args.seeds)
    print("mean       " + " ".join(f"{np.mean(v):8.2f}" for v in values.values()))
    print("min        " + " ".join(f"{np.min(v):8.2f}" for v in values.values()))
    print("s/plan     " + " ".join(f"{seconds[m] / n:8.2f}" for m in values))
    return 0


if __name__ == "__main__":
    sys.exit(main())
