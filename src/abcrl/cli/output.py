"""What the commands print and write: the result summary, progress lines, ``--out DIR``."""

from __future__ import annotations

import argparse
import json
import sys

from abcrl.diagnostics import summary_line
from abcrl.files.outdir import FinishedRun, OutDirError, check_out, write_out
from abcrl.net.jobspec import job_to_wire
from abcrl.net.messages import encode
from abcrl.sequential import (
    how_accepted,
    planned_label,
    pooled_line,
    posterior_shortfall,
    statistic_line,
)


def format_summary(result: dict, title: str = "abcrl solve") -> str:
    acc = result["accepted"]
    params = ", ".join(f"{k}={v:.4g}" for k, v in acc["params"].items())
    star = ", ".join(f"{v:.4g}" for v in result["theta_star"])
    v, s = result["values"], result["seconds"]
    planned = planned_label(result)
    return "\n".join(
        [
            f"{title}  env={result['env']}  seed={result['seed']}  N_dat={result['n_dat']}",
            f"  observed mean utility    {result['data_utility']:.3f}",
            f"  statistic                {statistic_line(result)}",
            f"  engine                   {result.get('settings', {}).get('engine', 'reference')}",
            f"  accepted ticket          {how_accepted(result)}",
            f"  accepted θ               {params}",
            f"  θ*                       {star}",
            f"  distance                 {acc['distance']:.4f}",
            *(
                [f"  diagnostics              {summary_line(result['diagnostics'])}"]
                if "diagnostics" in result
                else []
            ),
            *(
                [f"  planned in               {pooled_line(result['plan_models'])}"]
                if "plan_models" in result
                else []
            ),
            "  value in the real environment (mean discounted utility):",
            f"    {planned:<23}{v['abc_lspi']:9.3f}",
            f"    LSPI on the data       {v['lspi']:9.3f}",
            f"    random policy          {v['random']:9.3f}",
            f"  seconds: data {s.get('data', 0.0):.2f}, abc {s['abc']:.2f}, "
            f"planning {s['planning']:.2f}, lspi {s['lspi']:.2f}, "
            f"evaluation {s['evaluation']:.2f}, total {s['total']:.2f}",
        ]
    )


def print_result(result: dict, args: argparse.Namespace, title: str) -> None:
    """The shortfall note and the diagnostics' warnings on stderr; the result as JSON
    (``--json``) or the summary."""
    if note := posterior_shortfall(result):
        print(note, file=sys.stderr)
    for warning in result.get("diagnostics", {}).get("warnings", []):  # older journals: none
        print(f"warning: {warning}", file=sys.stderr)
    if args.json:
        json.dump(result, sys.stdout)
        sys.stdout.write("\n")
    else:
        print(format_summary(result, title))


def keep_for_out(args: argparse.Namespace, sim, prior):
    """An ``on_abc`` hook for solve and the result writer for ``--out DIR`` (or Nones).

    A DIR the run may not replace is refused here, before any work (OutDirError,
    a ValueError). The writer returns False after saying in one line on stderr
    that the folder could not be written: the caller still prints the result.
    """
    if not getattr(args, "out", None):
        return None, lambda result: True
    check_out(args.out, force=args.force)
    kept: dict = {}

    def on_abc(abc, planned) -> None:
        kept.update(abc=abc, planned=planned)

    def write(result: dict) -> bool:
        try:
            prior_ = prior or sim.default_prior()
            write_out(args.out, FinishedRun(result, kept["abc"], kept["planned"], sim, prior_),
                      encode_spec)  # fmt: skip
        except OutDirError as exc:
            print(f"abcrl {args.command}: {exc}; the result is on stdout only", file=sys.stderr)
            return False
        return True

    return on_abc, write


def encode_spec(job_id: str, job) -> bytes:
    """A job spec as the wire and the journal encode it."""
    return encode("job_spec", job_to_wire(job_id, job))


def round_progress(p) -> None:
    """One self-overwriting line per update of a cluster job's ABC (a terminal's stderr)."""
    if p.nearest_of:
        sys.stderr.write(
            f"\r  nearest rule: tickets {p.tickets:>7d} of {p.nearest_of} ({p.rate:7.0f}/s)  "
            f"samplers alive {p.samplers}   "
        )
        sys.stderr.flush()
        return
    sys.stderr.write(
        f"\r  round {p.round}  ε={p.epsilon:<10.4g} tickets {p.tickets:>7d} "
        f"({p.rate:7.0f}/s)  scanned {p.scan:>7d}  accepted so far {p.accepted}  "
        f"samplers alive {p.samplers}   "
    )
    sys.stderr.flush()
