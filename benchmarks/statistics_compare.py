"""Mean utility against discounted feature expectations as ABC's statistic.

See docs/algorithm.md#features.

The measurement behind ``--statistic features``, done without ε: both
statistics see the same draws: N_sam θ from the prior, N_trj
random-policy episodes each (ticket streams), and the same observed data.

- ``utility``: |Û_dat − Û_k|, abcrl's ``utility`` statistic.
- ``features``: the per-episode summary is the utility and the discounted
  feature expectation (1 − γ) Σ_t γ^t ψ(s_t) over the planner's RBF basis
  (17 numbers for a 2-D state). Each coordinate is scaled by its spread
  across the draws (the prior predictive), and the distance is the Euclidean
  norm of the scaled differences. (The product's statistic scales by a
  separate pilot of prior draws, so that a job's distances do not depend on
  its own draws.)

For each statistic and seed, the K nearest draws stand in for the posterior:
their mean |θ − θ*| per parameter, normalised by the prior's width (a prior
draw scores about 0.25), and the ABC-LSPI value of the nearest one.

    python benchmarks/statistics_compare.py --env mountain-car --ndat 100 --seeds 10
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _common import header

from abcrl import envs
from abcrl.basis import RBFBasis
from abcrl.planning import evaluate, plan
from abcrl.policies import RandomPolicy
from abcrl.rollout import simulate
from abcrl.seeding import Purpose, stream
from abcrl.sequential import SolveSettings, observe
from abcrl.statistics import (
    FeatureSummary,
    episode_summaries,
    feature_expectations,
    mean_summaries,
    summary_weights,
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="pendulum", choices=envs.names())
    ap.add_argument("--ndat", type=int, nargs="+", default=[100])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--nsam", type=int, default=1000)
    ap.add_argument("--ntrj", type=int, default=100)
    ap.add_argument("--nearest", type=int, default=20, help="K draws kept as the posterior")
    ap.add_argument("--eval-episodes", type=int, default=300)
    args = ap.parse_args()
    header("statistics: mean utility against discounted feature expectations")

    sim = envs.make(args.env)
    st = SolveSettings()
    horizon, gamma = st.horizon, st.gamma
    star = sim.theta_star_array()
    low, high = sim.state_bounds(star)
    basis = RBFBasis(low, high, st.lspi.rbf_per_dim)
    policy = RandomPolicy(sim.n_actions)
    prior = sim.default_prior()
    p_lo, p_hi = prior.support()
    names = sim.param_names
    print(f"{sim.name}: N_sam {args.nsam}, N_trj {args.ntrj}, K {args.nearest}, "
          f"{basis.n_features} features + utility")  # fmt: skip
    print("θ error: mean |θ − θ*| / prior width over the K nearest draws (prior draw ≈ 0.25)")

    for n_dat in args.ndat:
        rows = {"utility": [], "features": []}
        t0 = time.perf_counter()
        for seed in range(1, args.seeds + 1):
            data = observe(sim, n_dat, seed, horizon=horizon, gamma=gamma)
            psi = feature_expectations(data.transitions, n_dat, basis, gamma)
            data_s = mean_summaries(episode_summaries(data.utility, psi), 1)[0]
            theta = np.empty((args.nsam, sim.n_params))
            sim_s = np.empty((args.nsam, data_s.size))
            block = 50
            for k0 in range(0, args.nsam, block):
                ks = range(k0, min(k0 + block, args.nsam))
                rngs = [stream(seed, Purpose.TICKET, k) for k in ks]
                th = np.vstack([prior.sample(r, 1) for r in rngs])
                ep = simulate(sim, np.repeat(th, args.ntrj, axis=0), policy, rngs,
                              horizon=horizon, gamma=gamma, features=basis.features)  # fmt: skip
                theta[k0 : k0 + th.shape[0]] = th
                per_episode = episode_summaries(ep.utility, ep.feature_sums)
                sim_s[k0 : k0 + th.shape[0]] = mean_summaries(per_episode, th.shape[0])
            # Weights from these same draws (the product uses a separate pilot).
            features = FeatureSummary(basis, data_s, summary_weights(sim_s))
            distance = {
                "utility": np.abs(sim_s[:, 0] - data_s[0]),
                "features": features.distance(sim_s),
            }
            for name, d in distance.items():
                near = np.argsort(d, kind="stable")[: args.nearest]
                err = (np.abs(theta[near] - star) / (p_hi - p_lo)).mean(axis=0)
                planned = plan(sim, theta[near[0]], n_rol=st.n_rol, horizon=horizon, seed=seed,
                               settings=st.lspi)  # fmt: skip
                value = evaluate(sim, planned.policy, episodes=args.eval_episodes,
                                 horizon=st.eval_horizon, gamma=gamma, seed=seed)  # fmt: skip
                rows[name].append((err, value))
        print(f"\nN_dat {n_dat}, seeds 1–{args.seeds} ({time.perf_counter() - t0:.0f} s)")
        print(f"{'statistic':9s} | ABC-LSPI of the nearest | θ error, all | "
              + " | ".join(f"{n:>7s}" for n in names))  # fmt: skip
        for name, got in rows.items():
            err = np.mean([e for e, _ in got], axis=0)
            values = np.array([v for _, v in got])
            print(f"{name:9s} | {values.mean():8.1f} (min {values.min():6.1f}) | "
                  f"{err.mean():12.3f} | " + " | ".join(f"{e:7.3f}" for e in err))  # fmt: skip


if __name__ == "__main__":
    main()
