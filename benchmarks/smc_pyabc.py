"""abcrl's ABC-SMC against pyABC's on the same model, prior, distance and simulations.

pyABC is not a project dependency: run this in its own environment, e.g.
``python -m venv /tmp/bench && /tmp/bench/bin/pip install pyabc -e .``.

Per data seed (mountain car, ``--statistic`` features, N_dat 100):

- abcrl: ``abc_smc`` with population N, quantile q and ``--generations``, in
  this process on one core; its simulations are the tickets it simulated.
- pyABC: ``ABCSMC`` with the same N, ``QuantileEpsilon(alpha=q)``, its default
  ``MultivariateNormalTransition``, one core (``SingleCoreSampler``), and
  ``max_total_nr_simulations`` = abcrl's simulations. Its model function
  simulates a θ's N_trj episodes with abcrl's engine and returns abcrl's
  features distance to the same data (``abcrl.tickets.results_at``), so both
  sides simulate the same episodes per θ and judge them by the same distance.

Both sides are warmed up (one model call each) before their clocks start.
Printed per seed: each side's weighted posterior error mean |θ − θ*| per
parameter (θ* scores, neither sampler sees it), the ratio abcrl/pyABC, each
side's simulations and wall time, and simulations per second as a ratio.

    python benchmarks/smc_pyabc.py --seeds 0 1 [--engine fast]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import warnings

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
from _common import header, pin_to_one_core

from abcrl import envs
from abcrl.sequential import SolveSettings, observe, ticket_job
from abcrl.smc import SmcSettings, abc_smc
from abcrl.tickets import results_at


def error(theta: np.ndarray, weights: np.ndarray, star: np.ndarray) -> np.ndarray:
    return (weights[:, None] * np.abs(theta - star)).sum(axis=0)


def run_pyabc(job, sim, n: int, quantile: float, budget: int, seed: int):
    import pyabc

    names = sim.param_names
    calls = iter(range(1 << 62))

    def model(par) -> dict:
        theta = np.array([[par[name] for name in names]])
        rng = np.random.default_rng([seed, next(calls)])
        return {"d": float(results_at(job, np.array([0]), theta, [rng]).distance[0])}

    low, high = sim.default_prior().support()
    prior = pyabc.Distribution(**{
        name: pyabc.RV("uniform", lo, hi - lo)
        for name, lo, hi in zip(names, low, high, strict=True)
    })  # fmt: skip
    model(dict(zip(names, sim.theta_star_array(), strict=True)))  # warm-up, off the clock
    abc = pyabc.ABCSMC(
        model, prior, lambda x, x0: x["d"], population_size=n,
        eps=pyabc.QuantileEpsilon(alpha=quantile), sampler=pyabc.SingleCoreSampler(),
    )  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        abc.new(f"sqlite:///{tmp}/pyabc.db", {"d": 0.0})
        t0 = time.perf_counter()
        history = abc.run(max_total_nr_simulations=budget)
        seconds = time.perf_counter() - t0
        df, w = history.get_distribution()
        theta = df[list(names)].to_numpy()
        return theta, np.asarray(w) / np.sum(w), history.total_nr_simulations, seconds


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ndat", type=int, default=100)
    p.add_argument("--statistic", default="features")
    p.add_argument("--population", type=int, default=200)
    p.add_argument("--quantile", type=float, default=0.3)
    p.add_argument("--generations", type=int, default=8)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--engine", choices=("reference", "fast"), default="reference",
                   help="the engine both sides simulate with (pyABC's model function too)")
    args = p.parse_args()
    header("abcrl ABC-SMC against pyABC ABC-SMC, equal simulations, one core each")
    pin_to_one_core()
    warnings.simplefilter("ignore")
    sim = envs.make("mountain-car")
    star, names = sim.theta_star_array(), sim.param_names
    for seed in args.seeds:
        st = SolveSettings(n_dat=args.ndat, seed=seed, statistic=args.statistic,
                           engine=args.engine)  # fmt: skip
        data = observe(sim, st.n_dat, seed, horizon=st.horizon, gamma=st.gamma)
        job = ticket_job(sim, data, st)
        settings = SmcSettings(population=args.population, quantile=args.quantile,
                               generations=args.generations)  # fmt: skip
        abc_smc(job, SmcSettings(population=2, generations=1))  # warm-up, off the clock
        t0 = time.perf_counter()
        ours = abc_smc(job, settings)
        ours_s = time.perf_counter() - t0
        ours_sims = ours.accepted.tickets_simulated
        e_ours = error(ours.accepted.posterior.theta, ours.weights, star)
        theta, w, their_sims, their_s = run_pyabc(
            job, sim, args.population, args.quantile, ours_sims, seed
        )
        e_theirs = error(theta, w, star)
        print(f"seed {seed}: abcrl {ours_sims} simulations in {ours_s:.1f} s "
              f"({len(ours.generations)} generations); pyABC {their_sims} in {their_s:.1f} s")
        print("  error abcrl  " + " ".join(f"{n} {e:.3g}" for n, e in
                                           zip(names, e_ours, strict=True)))  # fmt: skip
        print("  error pyABC  " + " ".join(f"{n} {e:.3g}" for n, e in
                                           zip(names, e_theirs, strict=True)))  # fmt: skip
        print("  abcrl/pyABC  " + " ".join(f"{x:.2f}" for x in e_ours / e_theirs))
        rate = (ours_sims / ours_s) / (their_sims / their_s)
        print(f"  simulations/s: abcrl {ours_sims / ours_s:.0f}, pyABC "
              f"{their_sims / their_s:.1f}: {rate:.1f}x", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
