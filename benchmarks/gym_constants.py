"""CartPole constants from logs made by gymnasium's own dynamics at non-default values.

The log is written by gymnasium itself (its CartPoleEnv with the constant set and
the derived ``total_mass`` and ``polemass_length`` recomputed as its constructor
does), random policy, one episode per reset seed. abcrl then infers the constant
through the adapter (whose instances are built by the environment's own
``__init__`` with θ pinned) and the Python API. Per case and seed it prints the
posterior mean and sd against the prior's sd and the targets of issue 13:
masscart 3.0 under U(0.2, 5): |mean − 3| ≤ 0.5 and sd < prior sd / 2; length 1.5:
|mean − 1.5| ≤ 0.15.

    python benchmarks/gym_constants.py --seeds 1 2 3
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import header

import abcrl

#: (attribute, value in the log, prior (low, high), tolerance on the posterior mean)
CASES = {
    "masscart": (3.0, (0.2, 5.0), 0.5),
    "length": (1.5, (0.1, 3.0), 0.15),
    "masspole": (0.5, (0.01, 1.0), None),
}


def write_log(path: Path, attr: str, value: float, n: int, seed: int) -> None:
    import gymnasium

    env = gymnasium.make("CartPole-v1").unwrapped
    setattr(env, attr, value)
    env.total_mass = env.masspole + env.masscart  # as CartPoleEnv.__init__ derives them
    env.polemass_length = env.masspole * env.length
    rng = np.random.default_rng(seed)
    with path.open("w") as f:
        for i in range(n):
            env.reset(seed=seed * 100_000 + i)
            states, actions, rewards, term = [list(map(float, env.state))], [], [], False
            while not term and len(actions) < 500:
                a = int(rng.integers(2))
                _, r, term, _, _ = env.step(a)
                states.append(list(map(float, env.state)))
                actions.append(a)
                rewards.append(float(r))
            episode = {"states": states, "actions": actions, "rewards": rewards, "terminal": term}
            f.write(json.dumps(episode) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=["masscart", "length"], choices=list(CASES))
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--ndat", type=int, default=1000)
    ap.add_argument("--statistic", default="features")
    ap.add_argument("--nsam", type=int, default=500)
    ap.add_argument("--accept", type=int, default=20)
    args = ap.parse_args()
    header("CartPole constants from gymnasium's own dynamics")
    print(f"N_dat {args.ndat}, statistic {args.statistic}, nearest {args.accept} of {args.nsam}")
    print("case       seed  posterior mean   sd     prior sd  mean ok  sd < prior/2  seconds")
    with tempfile.TemporaryDirectory() as tmp:
        for case in args.cases:
            value, (lo, hi), tol = CASES[case]
            for seed in args.seeds:
                log = Path(tmp) / f"{case}-{seed}.jsonl"
                write_log(log, case, value, args.ndat, seed)
                t0 = time.perf_counter()
                result = abcrl.solve(
                    "gymnasium:CartPole-v1", data=log, seed=seed, statistic=args.statistic,
                    n_trj=100, n_sam=args.nsam, accept=args.accept, nearest=True, n_rol=200,
                    select_episodes=0, eval_episodes=20,
                    gymnasium={"params": [case], "reward_range": [0.0, 1.0]},
                    prior={case: {"dist": "uniform", "args": {"loc": lo, "scale": hi - lo}}},
                )  # fmt: skip
                seconds = time.perf_counter() - t0
                theta = result.posterior.theta[:, 0]
                mean, sd, prior_sd = theta.mean(), theta.std(), (hi - lo) / 12**0.5
                ok = "yes" if tol is None or abs(mean - value) <= tol else "NO"
                tight = "yes" if sd < prior_sd / 2 else "NO"
                print(f"{case}={value:<5g} {seed:4d}  {mean:14.3f} {sd:6.3f} {prior_sd:9.3f}  "
                      f"{ok:7s}  {tight:12s}  {seconds:7.1f}")  # fmt: skip


if __name__ == "__main__":
    main()
