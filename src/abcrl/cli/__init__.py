"""The ``abcrl`` command line: one module per command group, each small.

Nothing in abcrl imports this package; only the console scripts do. Usage
errors exit with code 2 and a message that names the value and what is
allowed (argparse's convention); a run that fails for other reasons exits 1.

=================  =====================================================
module             commands
=================  =====================================================
``solve``          ``abcrl solve``
``run``            ``abcrl run`` (a local cluster by default)
``online``         ``abcrl online``: the ABC-Thompson loop (a local cluster by default)
``experiment``     ``abcrl experiment offline|value-distribution``
``data``           ``abcrl data generate|check``
``report``         ``abcrl report DIR``
``envs``           ``abcrl envs``
``workers``        ``abcrl router|sampler|planner``, ``abcrl-sampler``, ``abcrl-planner``
=================  =====================================================

Shared option types and groups are in ``options``; turning options into a
job in ``jobs``; what commands print and write in ``output``.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from abcrl.cli import data, envs, experiment, online, report, run, solve, workers
from abcrl.cli.options import Parser

COMMANDS = (solve, run, online, experiment, data, report, workers, envs)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="abcrl", description="Likelihood-free Bayesian reinforcement learning (ABC-RL)."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in COMMANDS:
        command.add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
        status = args.func(args)
        sys.stdout.flush()  # a closed pipe shows here, not in Python's own flush at exit
        return status
    except BrokenPipeError:
        # `abcrl report DIR | head`: the reader left. Say nothing more, as other
        # command-line tools do, and point stdout at /dev/null so that Python's
        # own flush at exit does not raise again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + 13  # killed by SIGPIPE, as a shell reports it
