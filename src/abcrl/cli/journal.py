"""``abcrl jobs``: the journal's jobs and loop rounds, newest first, to resume or look up."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from abcrl.cli.options import file_path, loop_of, resume_command
from abcrl.code_id import code_id
from abcrl.files.journal import Journal, JournalError, default_path
from abcrl.services.coordinator.api import journaled_code, smc_run_of


def add(sub) -> None:
    p = sub.add_parser(
        "jobs",
        help="list the journal's jobs (id, simulator, engine, state, started, result)",
        description="The jobs of the journal that run and online keep, newest first: their id "
        "(for --resume), simulator, engine, state (finished, running under a live coordinator, or "
        "interrupted with its journaled tickets), when they started and, when finished, the "
        "accepted ticket, ε and the planned policy's value.",
    )
    p.add_argument(
        "--journal",
        type=file_path,
        metavar="FILE",
        help="the journal (default $ABCRL_JOURNAL or ~/.local/state/abcrl/journal.sqlite)",
    )
    p.add_argument("--json", action="store_true", help="one JSON list instead of the table")
    p.set_defaults(func=jobs)


def jobs(args: argparse.Namespace) -> int:
    path = Path(args.journal or default_path())
    if path.is_dir():
        print(f"abcrl jobs: journal {path}: is a directory, not a journal file", file=sys.stderr)
        return 2
    if not path.is_file():
        print(f"abcrl jobs: no journal at {path} (see --journal)", file=sys.stderr)
        return 2
    try:
        with Journal(path, read_only=True) as journal:
            rows = [_row(journal, job, args) for job in journal.jobs()]
    except JournalError as exc:
        print(f"abcrl jobs: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(rows))
        return 0
    if not rows:
        print(f"{path}: no jobs")
        return 0
    print(f"{path}: {len(rows)} job(s), newest first")
    for r in rows:
        print(f"  {r['id']:<28} {r['env']!s:<18} {r['engine'] or '?':<9} {r['started']}  "
              f"{_state(r)}")  # fmt: skip
    return 0


def _row(journal: Journal, job: dict, args: argparse.Namespace) -> dict:
    result = journal.result(job["id"]) if job["finished"] else None
    state = "finished" if job["finished"] else "running" if job["running"] else "interrupted"
    row = {
        "id": job["id"],
        "env": job["env"],
        "engine": job["engine"] if isinstance(job["engine"], str) else None,
        "state": state,
        "started": _when(job["created"]),
        "tickets": job["tickets"],
        "coordinator": job["running"],
    }
    if state == "interrupted":
        spec = journal.spec(job["id"])
        row["code"] = journaled_code(spec) if spec is not None else None
        if row["code"] == code_id():  # another code's tickets would mix with this one's
            run_id = smc_run_of(job["id"])  # ABC-SMC's generation g ≥ 1: its run
            loop = loop_of(run_id)
            which = ("online", loop) if loop else ("run", run_id)
            row["resume"] = resume_command(*which, args)
    if isinstance(result, dict) and isinstance(result.get("accepted"), dict):
        row["result"] = {
            "ticket": result["accepted"].get("ticket"),
            "epsilon": result.get("epsilon"),
            "abc_lspi": (result.get("values") or {}).get("abc_lspi"),
        }
    return row


def _state(r: dict) -> str:
    if r["state"] == "running":
        return f"running (coordinator {r['coordinator']}, {r['tickets']} tickets journaled)"
    if r["state"] == "interrupted" and "resume" in r:
        return f"interrupted, {r['tickets']} tickets journaled: {r['resume']}"
    if r["state"] == "interrupted":
        by = f"abcrl code {r['code']}" if r["code"] else "a spec that does not decode"
        return (f"interrupted, {r['tickets']} tickets journaled by {by} (this is "
                f"{code_id()}): it cannot be resumed")  # fmt: skip
    res = r.get("result") or {}
    ticket, eps, value = res.get("ticket"), res.get("epsilon"), res.get("abc_lspi")
    if not isinstance(ticket, int) or isinstance(ticket, bool):
        return "finished (its result in the journal is unreadable)"
    shown = f" at ε={eps:.4g}" if _is_number(eps) else ""
    if (run_id := smc_run_of(r["id"])) != r["id"]:  # ABC-SMC's generation g ≥ 1, unplanned
        return f"finished: generation {r['id'][len(run_id) + 2 :]} of {run_id}{shown}"
    # Whichever planner planned it (--planner): the value of the policy it handed back.
    shown += f", its policy's value {value:.3f}" if _is_number(value) else ""
    return f"finished: ticket {ticket}{shown}"


def _is_number(x: object) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _when(created: object) -> str:
    """The start time as local date and time; "?" for a row that holds no usable time."""
    try:
        return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(float(created)))
    except (TypeError, ValueError, OverflowError, OSError):
        return "?"
