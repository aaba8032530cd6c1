"""LSPI's memory and time: this checkout's against the LSPI of an earlier commit.

    python benchmarks/lspi_memory.py [--against 3fd6714] [--seeds 0 1 2] [--repeats 3]

Both LSPIs run in this process, on one core with one BLAS thread, on the same
transitions (mountain car at θ*, 2000 uniform-start random rollouts, the Fig. 3
plan's size, one set per seed), alternating, each warmed up first. The earlier
LSPI is ``src/abcrl/lspi.py`` at ``--against`` (3fd6714 kept every transition's
float64 features and its successor's whole). Printed per side: the fastest of
``--repeats`` runs, the peak of Python-traced memory above the transitions (a
separate, untimed run under tracemalloc), and how far apart the weights are.
"""

from __future__ import annotations

import argparse
import importlib.util
import pathlib
import subprocess
import sys
import tempfile
import time
import tracemalloc

import numpy as np
from _common import header, pin_to_one_core

ROOT = pathlib.Path(__file__).resolve().parents[1]


def earlier_lspi(rev: str):
    """The module src/abcrl/lspi.py as it was at ``rev``."""
    text = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{rev}:src/abcrl/lspi.py"],
        capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    path = pathlib.Path(tempfile.mkdtemp()) / f"lspi_{rev}.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location(f"lspi_{rev}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--against", default="3fd6714")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    pin_to_one_core()
    header(f"LSPI: this checkout against {args.against}")

    from abcrl import envs
    from abcrl import lspi as now
    from abcrl.basis import RBFBasis
    from abcrl.planning import _rollouts
    from abcrl.rollout import horizon_for

    then = earlier_lspi(args.against)
    sim = envs.make("mountain-car")
    sides = {args.against: then.lspi, "this checkout": now.lspi}
    print(f"{'seed':>4} {'rows':>8}  " + "  ".join(f"{k + ' s, MiB':>22}" for k in sides)
          + "  max |Δw| / max |w|")  # fmt: skip
    for seed in args.seeds:
        models, ro = _rollouts(sim, sim.theta_star_array(), n_rol=2000, horizon=horizon_for(0.99),
                               seed=seed, gamma=0.99)  # fmt: skip
        low, high = sim.state_bounds(models)
        basis = RBFBasis(low.min(axis=0), high.max(axis=0), 4)
        tr = ro.transitions
        best = {k: np.inf for k in sides}
        weights = {}
        for fn in sides.values():  # warm-up
            fn(tr, basis, sim.n_actions)
        for _ in range(args.repeats):
            for k, fn in sides.items():
                t = time.perf_counter()
                weights[k] = fn(tr, basis, sim.n_actions).policy.weights
                best[k] = min(best[k], time.perf_counter() - t)
        peak = {}
        for k, fn in sides.items():
            tracemalloc.start()
            fn(tr, basis, sim.n_actions)
            peak[k] = tracemalloc.get_traced_memory()[1] / 2**20
            tracemalloc.stop()
        w0, w1 = weights.values()
        apart = float(np.abs(w0 - w1).max() / np.abs(w0).max())
        cells = "  ".join(f"{best[k]:>11.3f} s {peak[k]:>6.0f} MiB" for k in sides)
        print(f"{seed:>4} {len(tr):>8}  {cells}  {apart:.1e}")
        ratio_t = best["this checkout"] / best[args.against]
        ratio_m = peak["this checkout"] / peak[args.against]
        print(f"     this checkout / {args.against}: time {ratio_t:.2f}×, "
              f"peak memory {ratio_m:.2f}×")  # fmt: skip


if __name__ == "__main__":
    main()
