"""The compiled limit: mountain car stepped in a numba-compiled loop, against the ticket engine.

numba is not a project dependency: run this in an environment that has it,
e.g. ``python -m venv /tmp/bench && /tmp/bench/bin/pip install numba -e .``.
Same work on both sides: N_trj = 100 episodes per θ, H = 459, the logged
random policy, random numbers included, one core.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

from _common import header, pin_to_one_core

pin_to_one_core()

import numpy as np  # noqa: E402

try:
    import numba
except ImportError:
    sys.exit("this benchmark needs numba (pip install numba); it is not a project dependency")

from env_steps import engine_rate  # noqa: E402

from abcrl import envs  # noqa: E402


@numba.njit(cache=True)
def _mountain_car(thetas, n_trj, horizon, seed):
    np.random.seed(seed)
    steps = 0
    for i in range(thetas.shape[0]):
        x_max, x_min, v_max, v_min = thetas[i, 0], thetas[i, 1], thetas[i, 2], thetas[i, 3]
        accel, gravity, noise = thetas[i, 4], thetas[i, 5], thetas[i, 6]
        for _ in range(n_trj):
            x = x_min + (x_max - x_min) * np.random.random()
            v = v_min + (v_max - v_min) * np.random.random()
            for _t in range(horizon):
                a = int(np.random.random() * 3.0)
                u = (a - 1) + noise * (2.0 * np.random.random() - 1.0)
                v = min(max(v + accel * u - gravity * np.cos(3.0 * x), v_min), v_max)
                x = x + v
                steps += 1
                if x < x_min:
                    x, v = x_min, 0.0
                if x >= x_max:
                    break
    return steps


def compiled_rate(tickets: int, repeats: int) -> float:
    sim = envs.make("mountain-car")
    thetas = sim.default_prior().sample(np.random.default_rng(0), tickets)
    _mountain_car(thetas[:1], 1, 5, 0)  # compile
    rates = []
    for r in range(repeats):
        t0 = time.perf_counter()
        steps = _mountain_car(thetas, 100, 459, r)
        rates.append(steps / (time.perf_counter() - t0))
    return statistics.median(rates)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--tickets", type=int, default=200)
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    header("mountain car env-steps/s on one core: numpy ticket engine vs numba loop")
    fast, _ = engine_rate("mountain-car", args.tickets, args.repeats)
    comp = compiled_rate(args.tickets, args.repeats)
    print(f"numpy ticket engine  {fast:10.3g} steps/s")
    print(f"numba compiled loop  {comp:10.3g} steps/s   (numba {numba.__version__})")
    print(f"engine / compiled    {fast / comp:10.2f}")


if __name__ == "__main__":
    main()
