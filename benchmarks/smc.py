"""ABC-SMC against rejection: the simulations each needs for the same posterior error.

Per data seed: the rejection sampler keeps the K nearest of --nsam prior draws (the
nearest rule: its best posterior for that many simulations); its error per
parameter is the mean |θ − θ*| over the kept sample. ABC-SMC (population K) runs
generation by generation on the same job; after each generation its weighted
error is compared with rejection's. Printed: the tickets SMC needed until its
error was at or below rejection's for every parameter, and for the parameters the
data identify (rejection's posterior sd ≤ 0.85 of the prior's, the diagnostics'
"identified" and "weakly identified"; no θ* in that), and the ratios to
rejection's --nsam. θ* is used only to score, never by either sampler.

    python benchmarks/smc.py --env mountain-car --ndat 100 --seeds 0-2
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings

import numpy as np
from _common import seed_range

from abcrl import envs
from abcrl.diagnostics import WEAKLY
from abcrl.rejection import AbcSettings, abc_rl
from abcrl.sequential import SolveSettings, observe, ticket_job
from abcrl.smc import SmcSettings, abc_smc


def error(theta: np.ndarray, weights: np.ndarray, star: np.ndarray) -> np.ndarray:
    return (weights[:, None] * np.abs(theta - star)).sum(axis=0)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="mountain-car", choices=envs.names())
    p.add_argument("--ndat", type=int, default=100)
    p.add_argument("--statistic", default="features")
    p.add_argument("--nsam", type=int, default=10_000, help="rejection's prior draws")
    p.add_argument("--keep", type=int, default=100, help="K: rejection keeps, SMC's population")
    p.add_argument("--generations", type=int, default=12)
    p.add_argument("--kernel", default="local", choices=("local", "global"))
    p.add_argument("--quantile", type=float, default=0.3)
    p.add_argument("--seeds", type=seed_range, default=seed_range("0-2"))
    p.add_argument("--engine", default="reference", choices=("reference", "fast"))
    args = p.parse_args()
    print("command: python " + " ".join(sys.argv), flush=True)
    warnings.simplefilter("ignore")
    sim = envs.make(args.env)
    star = sim.theta_star_array()
    names = sim.param_names
    ratios: dict[str, list] = {"identified": [], "all": []}
    for seed in args.seeds:
        nearest = AbcSettings(n_sam=args.nsam, nearest=True, accept=args.keep,
                              early_rejection=False)  # fmt: skip
        st = SolveSettings(n_dat=args.ndat, seed=seed, statistic=args.statistic,
                           engine=args.engine, abc=nearest)  # fmt: skip
        data = observe(sim, st.n_dat, seed, horizon=st.horizon, gamma=st.gamma)
        job = ticket_job(sim, data, st)  # no early rejection: nearest needs every distance
        t0 = time.perf_counter()
        rej = abc_rl(job, nearest)
        t1 = time.perf_counter()
        post = rej.posterior.theta
        e_rej = error(post, np.full(len(post), 1 / len(post)), star)
        prior_sd = sim.default_prior().sample(np.random.default_rng(0), 4000).std(axis=0)
        known = post.std(axis=0) <= WEAKLY * prior_sd
        print(f"seed {seed}: identified by the data (rejection's sd ≤ {WEAKLY} prior's): "
              + ", ".join(n for n, k in zip(names, known, strict=True) if k))
        print(f"seed {seed}: rejection, {args.keep} nearest of {args.nsam}: "
              f"{t1 - t0:.1f} s; error " + " ".join(f"{n} {e:.3g}" for n, e in
                                                   zip(names, e_rej, strict=True)), flush=True)
        reached: dict[str, int] = {}

        def heard(record, pop, weights, e_rej=e_rej, reached=reached, known=known) -> None:
            e = error(pop.theta, weights, star)
            ok = bool(np.all(e <= e_rej))
            print(f"  smc: needed {record['needed']:6d} tickets, ε {record['epsilon']:.3g}, "
                  "error/rejection's " + " ".join(f"{x:.2f}" for x in e / e_rej)
                  + ("  <= everywhere" if ok else ""), flush=True)  # fmt: skip
            if ok:
                reached.setdefault("all", record["needed"])
            if np.all(e[known] <= e_rej[known]):
                reached.setdefault("identified", record["needed"])

        t2 = time.perf_counter()
        settings = SmcSettings(population=args.keep, generations=args.generations,
                               kernel=args.kernel, quantile=args.quantile)  # fmt: skip
        abc_smc(job, settings, on_generation=heard)
        print(f"  smc: {time.perf_counter() - t2:.1f} s for {args.generations} generations")
        for which in ("identified", "all"):
            got = reached.get(which)
            ratios[which].append(None if got is None else round(got / args.nsam, 3))
            print(f"  {which} parameters: " + ("not reached" if got is None else
                  f"rejection's error reached with {got} tickets, {got / args.nsam:.3f} of "
                  f"its {args.nsam}"), flush=True)  # fmt: skip
    for which, r in ratios.items():
        print(f"ratio of tickets (SMC / rejection), {which} parameters, per seed: {r}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
