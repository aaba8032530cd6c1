"""``abcrl report DIR``: a text summary of an ``--out`` folder, and its pictures."""

from __future__ import annotations

import argparse
import sys

from abcrl.experiments.online_report import (
    OnlineReportError,
    is_online,
    online_plots,
    online_summary,
)
from abcrl.experiments.report import ReportError, check_axes, check_plotting, plots, summary


def add(sub) -> None:
    p = sub.add_parser(
        "report",
        help="summarise a job or online loop written with --out DIR, and draw its pictures",
        description="Print a text summary of DIR and write PNGs into it: the posterior "
        "sample against the prior and θ*, ε and acceptances per round, the distance "
        "distribution, and the returned policy's greedy actions (needs matplotlib). "
        "For an abcrl online folder: its rounds, and online.png drawn again.",
    )
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--no-plots", action="store_true", help="the text summary only")
    p.add_argument(
        "--axes",
        metavar="X,Y",
        help="the two state variables of the policy map, by name (default: the first two; "
        "the others are held at the middle of their bounds)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    axes = tuple(args.axes.split(",")) if args.axes else None
    if is_online(args.dir):
        return _online(args, axes)
    try:
        if not args.no_plots:
            check_axes(args.dir, axes)  # a bad name says so before anything is printed
        print(summary(args.dir))
        if not args.no_plots:
            try:  # the summary first: a missing matplotlib costs the figures only
                check_plotting()
            except ReportError as exc:
                raise ReportError(f"no figures: {exc}; or --no-plots") from None
            for path in plots(args.dir, map_axes=axes):
                print(f"  wrote {path}")
    except ReportError as exc:
        print(f"abcrl report: {exc}", file=sys.stderr)
        return 2
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
        print(f"abcrl report: {args.dir}: {_not_as_written(exc)}", file=sys.stderr)
        return 2
    return 0


def _not_as_written(exc: Exception) -> str:
    """A folder whose files abcrl did not write as they are (hand-edited, say): what broke."""
    what = f"no field {exc.args[0]!r}" if isinstance(exc, KeyError) else str(exc).split("\n")[0]
    return f"its files are not as abcrl wrote them (edited?): {what}"


def _online(args: argparse.Namespace, axes: tuple[str, ...] | None) -> int:
    if axes is not None:
        print(
            f"abcrl report: --axes {args.axes}: an online loop's folder has no policy map; "
            "drop --axes",
            file=sys.stderr,
        )
        return 2
    try:
        if not args.no_plots:
            check_plotting()
        print(online_summary(args.dir))
        if not args.no_plots:
            for path in online_plots(args.dir):
                print(f"  wrote {path}")
    except (OnlineReportError, ReportError) as exc:
        print(f"abcrl report: {exc}", file=sys.stderr)
        return 2
    return 0
