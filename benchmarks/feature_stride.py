"""What ψ's stride costs the answer: ``features`` at stride 1 against the others asked.

Mountain car by default, N_dat 100, the fast engine. Per seed and stride, on the
same log and the same ticket streams: the posterior error (mean |θ − θ*| of the
nearest ``--accept`` of ``--nsam`` draws, per parameter) and ABC's seconds; with
``--values`` also a whole ``solve`` (default settings, ``--epsilon 1``) and its
ABC-LSPI policy's value in the real environment. Each stride is then compared
with the first, seed by seed (paired).

    python benchmarks/feature_stride.py --seeds 50-69 --strides 1 auto [--values]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from _common import header, pin_to_one_core, seed_range

pin_to_one_core()

from abcrl import envs  # noqa: E402
from abcrl.auto_stride import stride_setting  # noqa: E402
from abcrl.kernels.engine import warm  # noqa: E402
from abcrl.rejection import AbcSettings, abc_rl  # noqa: E402
from abcrl.sequential import SolveSettings, observe, solve, ticket_job  # noqa: E402


def one(env: str, seed: int, stride: int, args: argparse.Namespace) -> dict:
    """The posterior error per parameter, the stride used, ABC's seconds (and the value)."""
    sim = envs.make(env)
    abc = AbcSettings(n_sam=args.nsam, accept=args.accept, nearest=True, early_rejection=False)
    settings = SolveSettings(n_dat=args.ndat, seed=seed, engine="fast", feature_stride=stride,
                             abc=abc)  # fmt: skip
    data = observe(sim, args.ndat, seed, horizon=settings.horizon, gamma=settings.gamma)
    job = ticket_job(sim, data, settings)
    t0 = time.perf_counter()
    accepted = abc_rl(job, abc)
    seconds = time.perf_counter() - t0
    error = np.abs(accepted.posterior.theta - sim.theta_star_array()).mean(axis=0)
    out = {"error": error, "stride": job.features.stride, "abc": seconds}
    if args.values:
        whole = SolveSettings(n_dat=args.ndat, seed=seed, engine="fast", feature_stride=stride,
                              abc=AbcSettings(epsilon=1.0))  # fmt: skip
        out["value"] = solve(sim, whole, data=data)["values"]["abc_lspi"]
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--env", default="mountain-car")
    p.add_argument("--seeds", type=seed_range, default=seed_range("50-69"))
    p.add_argument("--ndat", type=int, default=100)
    p.add_argument("--strides", nargs="+", default=["1", "auto"], help="auto or 1 … 1000")
    p.add_argument("--nsam", type=int, default=4000)
    p.add_argument("--accept", type=int, default=100)
    p.add_argument("--values", action="store_true", help="also solve and judge the policy")
    args = p.parse_args()
    strides = [stride_setting(s if s == "auto" else int(s)) for s in args.strides]
    header(f"posterior error and value, features' strides {args.strides}, {args.env}")
    warm()
    names = envs.make(args.env).param_names
    runs = {m: [one(args.env, seed, m, args) for seed in args.seeds] for m in strides}
    base = runs[strides[0]]
    for m, rs in runs.items():
        used = sorted({r["stride"] for r in rs})
        err = np.mean([r["error"] for r in rs], axis=0)
        line = ", ".join(f"{n} {e:.4g}" for n, e in zip(names, err, strict=True))
        print(f"stride {m!s:>5s} (used {used}): mean |θ − θ*| {line}; "
              f"ABC {sum(r['abc'] for r in rs):.2f} s")  # fmt: skip
        if m != strides[0]:
            rel = [100 * (np.mean([r["error"][i] for r in rs])
                          / np.mean([b["error"][i] for b in base]) - 1)
                   for i in range(len(names))]  # fmt: skip
            print("   against the first: " + ", ".join(
                f"{n} {x:+.1f} %" for n, x in zip(names, rel, strict=True)))  # fmt: skip
        if args.values:
            values = [r["value"] for r in rs]
            print(f"   ABC-LSPI value: mean {statistics.mean(values):.2f}, worst {min(values):.2f}")
            if m != strides[0]:
                diff = [r["value"] - b["value"] for r, b in zip(rs, base, strict=True)]
                print(f"   paired difference against the first: {statistics.mean(diff):+.2f} "
                      f"(sd {statistics.stdev(diff):.2f})")  # fmt: skip
    print(f"(seeds {args.seeds[0]}…{args.seeds[-1]}, N_dat {args.ndat}, nearest {args.accept} "
          f"of {args.nsam} draws, early rejection off for the error)")  # fmt: skip


if __name__ == "__main__":
    main()
