"""``abcrl-planner --connect ENDPOINT [--name NAME]``: one planner process."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from abcrl.services.common import setup_logging, stop_on_signals
from abcrl.services.sampler.main import add_worker_options

from abcrl.net import keys
from abcrl.net.session import ConnectError, client_config, open_session


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="abcrl-planner", description=__doc__)
    add_worker_options(p, "planner")
    args = p.parse_args(argv)
    from abcrl.services.planner.worker import Planner

    name = args.name or keys.default_name("planner")
    log = setup_logging("planner", name, args.verbose)
    stop = stop_on_signals()
    try:
        conf = client_config(args.connect, config_file=args.config)
        with open_session(conf, ", ".join(args.connect)) as session:
            Planner(session, name, log).run(stop)
    except ConnectError as exc:
        print(f"abcrl-planner: {exc}", file=sys.stderr)
        return 1
    log.info("stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
