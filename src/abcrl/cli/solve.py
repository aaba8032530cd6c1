"""``abcrl solve``: ABC-LSPI, the LSPI baseline and the random policy in one process."""

from __future__ import annotations

import argparse
import sys

from abcrl.cli import options
from abcrl.cli.jobs import check_job_source, resolve_job
from abcrl.cli.output import keep_for_out, print_result
from abcrl.envs.valid import InvalidTheta
from abcrl.rejection import NoModelAccepted
from abcrl.sequential import solve
from abcrl.user_errors import SimulatorError


def add(sub) -> None:
    p = sub.add_parser(
        "solve",
        help="ABC-LSPI and the LSPI baseline in one process (the sequential reference)",
        description="Draw N_dat random-policy episodes from the real environment, run ABC-LSPI "
        "and LSPI on them, evaluate both and the random policy. A job file (TOML, "
        "docs/job-files.md) may give the job; flags override its values.",
        allow_abbrev=False,
    )
    options.add_job(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    check_job_source(args, "a job file")
    try:
        sim, settings, prior, data, _ = resolve_job(args)
        on_abc, write_out = keep_for_out(args, sim, prior)
    except ValueError as exc:  # job-file fields, limits, names, data files, --out DIR
        print(f"abcrl solve: {exc}", file=sys.stderr)
        return 2
    try:
        result = solve(sim, settings, prior, data=data, on_abc=on_abc)
    except NoModelAccepted as exc:
        print(f"abcrl solve: {exc}", file=sys.stderr)
        return 1
    except InvalidTheta as exc:  # e.g. a prior whose draws overflow to inf
        print(f"abcrl solve: the prior drew an invalid model: {exc}", file=sys.stderr)
        return 2
    except SimulatorError as exc:  # a simulator's error or NaN the contract's rows missed
        print(f"abcrl solve: {exc}", file=sys.stderr)
        return 2
    written = write_out(result)
    print_result(result, args, "abcrl solve")
    return 0 if written else 1
