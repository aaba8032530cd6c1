"""``abcrl router``, ``abcrl sampler``, ``abcrl planner``; ``abcrl-sampler``, ``abcrl-planner``.

Each starts one long-running role of the cluster (abcrl.services) and stops
cleanly on SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from abcrl.cli.options import Parser, add_connect
from abcrl.net import keys
from abcrl.net.session import ConfigError, ConnectError
from abcrl.services.common import NameRefused, serve, serve_router
from abcrl.services.planner.worker import Planner
from abcrl.services.sampler.worker import Sampler

ROLES = {"sampler": Sampler, "planner": Planner}


def add(sub) -> None:
    p = sub.add_parser(
        "router",
        help="a zenoh router for the cluster",
        description="A zenoh router for the cluster.",
    )
    p.add_argument(
        "--listen",
        action="append",
        required=True,
        metavar="ENDPOINT",
        help="e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    p.add_argument("--config", metavar="FILE", help="zenoh JSON5 config to start from")
    p.set_defaults(func=router)
    for role in ROLES:
        p = sub.add_parser(
            role,
            help=f"a {role} worker (also abcrl-{role})",
            description=f"One abcrl {role} process.",
        )
        add_worker_options(p, role)
        p.set_defaults(func=lambda args, role=role: worker(role, args))


def add_worker_options(p: argparse.ArgumentParser, role: str) -> None:
    add_connect(p, required=True)
    p.add_argument("--name", type=_name, help=f"{role} name (default {role}-HOST-PID-RANDOM)")
    p.add_argument("--verbose", action="store_true", help="log every step")
    p.add_argument(
        "--allow",
        action="append",
        default=[],
        metavar="MODULE",
        help="also run simulators from this module or package (repeatable); "
        "by default only the built-ins",
    )


def worker(role: str, args: argparse.Namespace) -> int:
    try:
        serve(
            role, ROLES[role], connect=args.connect, config=args.config, name=args.name,
            allow=tuple(args.allow), verbose=args.verbose,
        )  # fmt: skip
    except ConfigError as exc:
        print(f"abcrl-{role}: {exc}", file=sys.stderr)
        return 2
    except (ConnectError, NameRefused) as exc:
        print(f"abcrl-{role}: {exc}", file=sys.stderr)
        return 1
    return 0


def router(args: argparse.Namespace) -> int:
    try:
        serve_router(args.listen, args.config)
    except ConfigError as exc:
        print(f"abcrl router: {exc}", file=sys.stderr)
        return 2
    except ConnectError as exc:
        print(f"abcrl router: {exc}", file=sys.stderr)
        return 1
    return 0


def _main(role: str, argv: Sequence[str] | None) -> int:
    p = Parser(prog=f"abcrl-{role}", description=f"One abcrl {role} process.")
    add_worker_options(p, role)
    return worker(role, p.parse_args(argv))


def sampler_main(argv: Sequence[str] | None = None) -> int:
    """The ``abcrl-sampler`` console script (one per core)."""
    return _main("sampler", argv)


def planner_main(argv: Sequence[str] | None = None) -> int:
    """The ``abcrl-planner`` console script."""
    return _main("planner", argv)


def _name(text: str) -> str:
    try:
        return keys.check_name(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
