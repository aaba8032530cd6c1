"""``abcrl-sampler --connect ENDPOINT [--name NAME]``: one sampler process (one per core)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from abcrl.services.common import setup_logging, stop_on_signals

from abcrl.net import keys
from abcrl.net.session import ConnectError, client_config, open_session


def add_worker_options(p: argparse.ArgumentParser, role: str) -> None:
    p.add_argument(
        "--connect",
        action="append",
        required=True,
        metavar="ENDPOINT",
        help="router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    p.add_argument("--config", metavar="FILE", help="zenoh JSON5 config to start from")
    p.add_argument("--name", type=_name, help=f"{role} name (default {role}-HOST-PID-RANDOM)")
    p.add_argument("--verbose", action="store_true", help="log every block")


def _name(text: str) -> str:
    try:
        return keys.check_name(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="abcrl-sampler", description=__doc__)
    add_worker_options(p, "sampler")
    args = p.parse_args(argv)
    from abcrl.services.sampler.worker import Sampler

    name = args.name or keys.default_name("sampler")
    log = setup_logging("sampler", name, args.verbose)
    stop = stop_on_signals()
    try:
        conf = client_config(args.connect, config_file=args.config)
        with open_session(conf, ", ".join(args.connect)) as session:
            Sampler(session, name, log).run(stop)
    except ConnectError as exc:
        print(f"abcrl-sampler: {exc}", file=sys.stderr)
        return 1
    log.info("stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
