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

from abcrl import __version__
from abcrl.cli import data, envs, experiment, journal, online, report, run, solve, workers
from abcrl.cli.options import Parser
from abcrl.code_id import code_id
from abcrl.heap import keep_freed_memory

COMMANDS = (solve, run, online, experiment, data, report, journal, workers, envs)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="abcrl", description="Likelihood-free Bayesian reinforcement learning (ABC-RL)."
    )
    parser.add_argument(  # the code id: what workers compare (abcrl.code_id)
        "--version", action="version", version=f"abcrl {__version__}, code {code_id()}"
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in COMMANDS:
        command.add(sub)
    _own_errors(parser)
    return parser


def _own_errors(parser: argparse.ArgumentParser) -> None:
    """Every command reports its own usage errors (``abcrl data check: …``), unknown
    arguments included, through its parser's ``error``, kept as the ``error`` default."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                child.set_defaults(error=child.error, prog=child.prog)
                _own_errors(child)


def main(argv: Sequence[str] | None = None) -> int:
    keep_freed_memory()  # every command's process is long-lived or plans: abcrl.heap says why
    args = None
    try:
        parser = build_parser()
        args, unknown = parser.parse_known_args(list(sys.argv[1:] if argv is None else argv))
        if unknown:  # said by the command given, not by abcrl
            getattr(args, "error", parser.error)(f"unrecognized arguments: {' '.join(unknown)}")
        status = args.func(args)
        sys.stdout.flush()  # a closed pipe shows here, not in Python's own flush at exit
        return status
    except KeyboardInterrupt:  # Ctrl-C in a command that keeps nothing to resume from
        if sys.stderr.isatty():
            sys.stderr.write("\n")  # off the ^C
        print(f"{getattr(args, 'prog', 'abcrl')}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # `abcrl report DIR | head`: the reader left. Say nothing more, as other
        # command-line tools do, and point stdout at /dev/null so that Python's
        # own flush at exit does not raise again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + 13  # killed by SIGPIPE, as a shell reports it
