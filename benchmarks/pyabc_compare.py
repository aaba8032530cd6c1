"""pyABC doing rejection ABC on the same simulator, prior and distance, same cores.

pyABC is not a project dependency: run this in its own environment, e.g.
``python -m venv /tmp/bench && /tmp/bench/bin/pip install pyabc -e .``.

Both sides simulate the same number of prior draws θ of mountain car, each
with N_trj = 100 random-policy episodes of H = 459 steps, the distance
|Û_dat − Û_θ|, on 2 processes. pyABC calls a model function once per θ
(which simulates its 100 episodes vectorised with abcrl's engine); abcrl's
samplers simulate blocks of tickets in lockstep. ε is set so that every draw
is accepted: one generation of rejection ABC, N simulations.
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
from abcrl.policies import RandomPolicy
from abcrl.rollout import episodes_in_model
from abcrl.sequential import SolveSettings, observe, ticket_job
from abcrl.tickets import compute_tickets

SIM = envs.make("mountain-car")
DATA_U = float(observe(SIM, 100, 0, horizon=459, gamma=0.99).utility.mean())


def model(par: dict) -> dict:
    theta = np.array([par[n] for n in SIM.param_names])
    ep = episodes_in_model(
        SIM, theta, 100, RandomPolicy(3), np.random.default_rng(), horizon=459, gamma=0.99
    )
    return {"u": float(ep.utility.mean())}


def distance(x: dict, x0: dict) -> float:
    return abs(x["u"] - x0["u"])


def pyabc_rate(n: int, procs: int) -> float:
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


def _block(k0: int, k1: int) -> int:
    job = ticket_job(SIM, DATA_U, SolveSettings(n_dat=100, statistic="utility"))
    compute_tickets(job, k0, k1)
    return k1 - k0


def abcrl_rate(n: int, procs: int, block: int = 100) -> float:
    ranges = [(k, min(k + block, n)) for k in range(0, n, block)]
    with ProcessPoolExecutor(procs, mp_context=get_context("spawn")) as pool:
        list(pool.map(_block, [0] * procs, [1] * procs))  # start the workers
        t0 = time.perf_counter()
        done = sum(pool.map(_block, *zip(*ranges, strict=True)))
        dt = time.perf_counter() - t0
    return done / dt


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--n", type=int, default=2000, help="simulations (prior draws) per side")
    p.add_argument("--procs", type=int, default=2)
    args = p.parse_args()
    header(
        f"rejection ABC throughput, mountain car, {args.n} draws × 100 episodes, "
        f"{args.procs} processes"
    )
    ours = abcrl_rate(args.n, args.procs)
    theirs = pyabc_rate(args.n, args.procs)
    import pyabc

    print(f"abcrl (ticket blocks of 100)   {ours:9.1f} simulations/s")
    print(f"pyABC {pyabc.__version__:8s} (one θ per call) {theirs:9.1f} simulations/s")
    print(f"ratio                          {ours / theirs:9.1f}×  (target ≥ 50×)")


if __name__ == "__main__":
    main()
