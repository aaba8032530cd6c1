"""``abcrl envs [--env SIMULATOR]``: the simulators, their parameters, θ* and default prior."""

from __future__ import annotations

import argparse
import sys

from abcrl import envs
from abcrl.cli.options import simulator


def add(sub) -> None:
    p = sub.add_parser(
        "envs",
        help="the simulators: parameters, θ* and default prior",
        description="Without --env: the built-in simulators and the installed entry points. "
        "With --env: that simulator (a module:Class is imported to describe it).",
    )
    p.add_argument("--env", type=simulator, metavar="SIMULATOR", help="describe this one")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.env is not None:
        try:
            print(describe(envs.make(args.env)))
        except (ValueError, ImportError) as exc:
            print(f"abcrl envs: {exc}", file=sys.stderr)
            return 2
        return 0
    for name in envs.names():
        print(describe(envs.make(name)))
    for name, path in sorted(envs.entry_points().items()):
        print(f"{name}: entry point {path} (abcrl envs --env {name} describes it)")
    return 0


def describe(sim: envs.Simulator) -> str:
    """The simulator's actions, state, and per parameter θ* and default prior."""
    spec = sim.default_prior().to_spec()
    if spec["kind"] == "box":
        priors = [f"U({a:g}, {b:g})" for a, b in zip(spec["low"], spec["high"], strict=True)]
    else:
        priors = [
            f"{p['dist']}({', '.join(f'{k}={v:g}' for k, v in p['args'].items())})"
            for p in spec["params"]
        ]
    lines = [f"{sim.name}: {sim.n_actions} actions, state ({', '.join(sim.state_names)})"]
    for p, t, prior in zip(sim.param_names, sim.theta_star, priors, strict=True):
        lines.append(f"  {p:8s} θ*={t:<8g} prior {prior}")
    return "\n".join(lines)
