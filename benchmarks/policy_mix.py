"""Speed of a many-policy log's tickets: linear-greedy policies stacked vs one by one.

    python benchmarks/policy_mix.py [--policies 10] [--tickets 125] [--repeats 3]

An online loop's log holds a policy per round. Both sides simulate the same
tickets (same θ, same streams, same rows, one core, one warm-up pass each) of
mountain car under P linear-greedy policies of one basis shape, 10 episodes
each: PolicyMix(stack=True), the default, against stack=False (each policy on
its own rows). The actions, hence the episodes, are identical; the script checks.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time

import numpy as np

from abcrl import envs
from abcrl.basis import RBFBasis
from abcrl.policies import LinearGreedyPolicy
from abcrl.policy_mix import PolicyMix
from abcrl.rollout import simulate
from abcrl.seeding import Purpose, stream


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--policies", type=int, default=10)
    p.add_argument("--tickets", type=int, default=125)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    print("command:", shlex.join([sys.executable, *sys.argv]))
    sim = envs.make("mountain-car")
    prior = sim.default_prior()
    rng = np.random.default_rng(0)
    policies = []
    for i in range(args.policies):  # bases over prior draws' boxes, as plans in them are
        low, high = sim.state_bounds(prior.sample(np.random.default_rng(i), 1))
        basis = RBFBasis(low[0], high[0], 4)
        policies.append(LinearGreedyPolicy(basis, rng.normal(size=(3, basis.n_features))))
    counts = (10,) * args.policies
    theta = np.vstack([prior.sample(stream(1, Purpose.TICKET, k), 1) for k in range(args.tickets)])
    rows = np.repeat(theta, sum(counts), axis=0)

    def run(stack: bool):
        streams = [stream(1, Purpose.TICKET, k) for k in range(args.tickets)]
        mix = PolicyMix(tuple(policies), counts, stack=stack)
        t0 = time.perf_counter()
        ep = simulate(sim, rows, mix, streams, horizon=459, gamma=0.99)
        return time.perf_counter() - t0, ep.utility

    times = {True: [], False: []}
    results = {}
    for stack in (True, False):
        run(stack)  # warm-up
    for _ in range(args.repeats):
        for stack in (True, False):
            dt, u = run(stack)
            times[stack].append(dt)
            results[stack] = u
    same = np.array_equal(results[True], results[False])
    a, b = min(times[True]), min(times[False])
    print(f"{args.tickets} tickets x {sum(counts)} episodes, {args.policies} policies, one core; "
          f"best of {args.repeats}")  # fmt: skip
    print(f"  stacked     {a:.3f} s")
    print(f"  one by one  {b:.3f} s")
    print(f"  ratio       {b / a:.2f}x (equal work; identical episodes: {same})")


if __name__ == "__main__":
    main()
