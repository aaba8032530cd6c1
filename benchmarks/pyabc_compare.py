"""pyABC doing rejection ABC on the same simulator, prior and distance, same cores.

pyABC is not a project dependency: run this in its own environment, e.g.
``python -m venv /tmp/bench && /tmp/bench/bin/pip install pyabc numba -e .``.

**Equal work** (the headline ratio): both sides simulate the same number of prior
draws θ of mountain car, each with N_trj = 100 random-policy episodes of H = 459
steps to the end, the distance |Û_dat − Û_θ|, on the same processes, with the
same engine (``--engine``). pyABC calls a model function once per θ, which
simulates its 100 episodes vectorised with abcrl's engine; abcrl simulates blocks
of tickets in lockstep, early rejection off. ε is set so that every draw is
accepted: one generation of rejection ABC, N simulations. Both sides are warmed
first: abcrl's pool starts and runs a block (and loads the fast engine's kernels);
pyABC runs a small generation, whose forked workers inherit the loaded kernels
(pyABC forks its workers anew for every generation: that cost is its own).

**abcrl's defaults** (labelled as such: not equal work): the same, with early
rejection on, which stops most tickets once they are certainly rejected at ε 0.01.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

from _common import header

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from abcrl import envs
from abcrl.kernels.engine import simulate_fast, warm
from abcrl.policies import RandomPolicy
from abcrl.policy_mix import PolicyMix
from abcrl.rejection import AbcSettings
from abcrl.rollout import episodes_in_model
from abcrl.sequential import SolveSettings, observe, ticket_job
from abcrl.tickets import compute_tickets

SIM = envs.make("mountain-car")
DATA_U = float(observe(SIM, 100, 0, horizon=459, gamma=0.99).utility.mean())
ENGINE = os.environ.get("BENCH_ENGINE", "reference")  # the children read it too


def model(par: dict) -> dict:
    theta = np.array([par[n] for n in SIM.param_names])
    if ENGINE == "fast":
        rows = np.broadcast_to(theta, (100, theta.size))
        key = np.random.default_rng().integers(2**64, dtype=np.uint64, size=1)
        mix = PolicyMix((RandomPolicy(3),), (100,))
        ep = simulate_fast(SIM, rows, mix, key, horizon=459, gamma=0.99)
    else:
        ep = episodes_in_model(
            SIM, theta, 100, RandomPolicy(3), np.random.default_rng(), horizon=459, gamma=0.99
        )
    return {"u": float(ep.utility.mean())}


def distance(x: dict, x0: dict) -> float:
    return abs(x["u"] - x0["u"])


def pyabc_rate(n: int, procs: int) -> float:
    _pyabc_generation(max(2 * procs, 20), procs)  # warm-up
    return _pyabc_generation(n, procs)


def _pyabc_generation(n: int, procs: int) -> float:
    import pyabc

    low, high = SIM.default_prior().support()
    prior = pyabc.Distribution(
        **{
            name: pyabc.RV("uniform", lo, hi - lo)
            for name, lo, hi in zip(SIM.param_names, low, high, strict=True)
        }
    )
    sampler = pyabc.sampler.MulticoreEvalParallelSampler(n_procs=procs)
    abc = pyabc.ABCSMC(
        model, prior, distance, population_size=n, sampler=sampler, eps=pyabc.ListEpsilon([1e12])
    )
    db = Path(tempfile.mkdtemp()) / "pyabc.db"
    abc.new(f"sqlite:///{db}", {"u": DATA_U})
    t0 = time.perf_counter()
    history = abc.run(max_nr_populations=1)
    dt = time.perf_counter() - t0
    sims = history.total_nr_simulations
    return sims / dt


def _block(k0: int, k1: int, early: bool) -> int:
    abc = AbcSettings(early_rejection=early)
    job = ticket_job(SIM, DATA_U, SolveSettings(n_dat=100, statistic="utility", abc=abc,
                                                engine=ENGINE))  # fmt: skip
    compute_tickets(job, k0, k1)
    return k1 - k0


def abcrl_rate(n: int, procs: int, early: bool, block: int = 100) -> float:
    ranges = [(k, min(k + block, n)) for k in range(0, n, block)]
    with ProcessPoolExecutor(procs, mp_context=get_context("spawn")) as pool:
        list(pool.map(_block, [0] * procs, [1] * procs, [early] * procs))  # start the workers
        t0 = time.perf_counter()
        done = sum(pool.map(_block, *zip(*ranges, strict=True), [early] * len(ranges)))
        dt = time.perf_counter() - t0
    return done / dt


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--n", type=int, default=2000, help="simulations (prior draws) per side")
    p.add_argument("--procs", type=int, default=2)
    p.add_argument("--engine", choices=("reference", "fast"), default="reference")
    args = p.parse_args()
    global ENGINE
    ENGINE = os.environ["BENCH_ENGINE"] = args.engine  # spawned workers import it so
    header(
        f"rejection ABC throughput, mountain car, {args.n} draws × 100 episodes, "
        f"{args.procs} processes, {args.engine} engine"
    )
    if ENGINE == "fast":
        warm()  # before pyABC forks: its workers inherit the loaded kernels
    equal = abcrl_rate(args.n, args.procs, early=False)
    theirs = pyabc_rate(args.n, args.procs)
    defaults = abcrl_rate(args.n, args.procs, early=True)
    import pyabc

    print(f"abcrl, every draw to the end      {equal:9.1f} simulations/s")
    print(f"pyABC {pyabc.__version__:8s} (one θ per call)    {theirs:9.1f} simulations/s")
    print(f"ratio at equal work               {equal / theirs:9.1f}×  (target ≥ 50×)")
    print(f"abcrl's defaults (early rejection at ε 0.01; NOT equal work) {defaults:9.1f} sims/s, "
          f"{defaults / theirs:.1f}× pyABC's")  # fmt: skip


if __name__ == "__main__":
    main()
