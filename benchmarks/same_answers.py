"""Same answers before and after a change: `abcrl solve` and `abcrl run` JSON, timings aside.

A refactoring must not change any answer. This script runs a fixed set of jobs through
the command line only (`PYTHON -m abcrl ...` in a subprocess, never abcrl's modules), so
the same script works on any code layout:

    python benchmarks/same_answers.py save DIR      # record DIR/<case>.<command>.json
    python benchmarks/same_answers.py compare DIR   # run again; exit 1 if anything differs

Each result is normalised by dropping the fields listed in DROPPED (timings, and what
differs between two runs of the same code); every other leaf (θ, distances, policy
weights, values, ticket counts, posterior) must be equal, floats bit for bit: a leaf is
compared as its JSON text, which for a float is the shortest text that reads back to
the same double (repr), so -0.0 ≠ 0.0 and 1 ≠ 1.0.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent  # the repository: jobs run with it as cwd
PLUGIN_PATH = str(ROOT / "tests")  # tests/plugins/drift.py, as tests/test_plugins.py uses
COMMANDS = ("solve", "run")
RUN_ONLY = ["--no-journal"]  # `run` on its default local cluster, no journal file

# case -> (arguments of both solve and run, extra environment)
CASES: dict[str, tuple[str, dict[str, str]]] = {
    "pendulum": ("--env pendulum --ndat 100 --seed 4242", {}),
    "mountain-car-utility": ("--env mountain-car --ndat 100 --seed 5151 --statistic utility", {}),
    "mountain-car-features": (
        "--env mountain-car --ndat 50 --seed 5152 --statistic features --epsilon 1",
        {},
    ),
    "cartpole": ("tests/data/cartpole.toml", {}),  # a gymnasium job file (relative to ROOT)
    "plugin": (
        "--env plugins.drift:DriftWalk --ndat 20 --statistic utility --nsam 200 --nrol 300"
        " --eval-episodes 100",
        {"PYTHONPATH": PLUGIN_PATH},  # a local cluster allows the plugin's module by itself
    ),
}

# Per command, the JSON paths removed before saving or comparing, each for a reason; found
# by saving twice with the same code. Everything else must be equal.
DROPPED: dict[str, list[tuple[str, ...]]] = {
    "solve": [
        ("seconds",),  # wall-clock timings
    ],
    "run": [
        ("seconds",),  # wall-clock timings
        ("job",),  # a fresh random job id each run
        ("workers",),  # keyed by local-<coordinator pid>-sampler-<i>; who got which lease
        # (and whether an idle sampler is listed at all) depends on scheduling
        ("tickets_simulated",),  # samplers run ahead of the decision by a timing-dependent
        # number of tickets (README); solve's count, and the answer, are still compared
    ],
}


def command_line(python: str, case: str, command: str) -> tuple[list[str], dict[str, str]]:
    args, env = CASES[case]
    extra = RUN_ONLY if command == "run" else []
    return [python, "-m", "abcrl", command, *shlex.split(args), *extra, "--json"], env


def shown(argv: list[str], env: dict[str, str]) -> str:
    return " ".join([*(f"{k}={shlex.quote(v)}" for k, v in env.items()), shlex.join(argv)])


def drop(tree: Any, path: tuple[str, ...]) -> None:
    head, rest = path[0], path[1:]
    if not isinstance(tree, dict) or head not in tree:
        return
    if rest:
        drop(tree[head], rest)
    else:
        del tree[head]


def normalised(result: dict[str, Any], command: str) -> dict[str, Any]:
    for path in DROPPED[command]:
        drop(result, path)
    return result


def leaves(tree: Any, prefix: str = "") -> dict[str, str]:
    """Every leaf's path (e.g. `policy.weights[2][16]`) and its JSON text."""
    if isinstance(tree, dict) and tree:
        out: dict[str, str] = {}
        for key, value in tree.items():
            out.update(leaves(value, f"{prefix}.{key}" if prefix else key))
        return out
    if isinstance(tree, list) and tree:
        out = {}
        for i, value in enumerate(tree):
            out.update(leaves(value, f"{prefix}[{i}]"))
        return out
    return {prefix: json.dumps(tree)}


def differences(saved: dict[str, Any], now: dict[str, Any]) -> list[str]:
    a, b = leaves(saved), leaves(now)
    missing = "(absent)"
    return [
        f"{path}: saved {a.get(path, missing)}, now {b.get(path, missing)}"
        for path in dict.fromkeys([*a, *b])  # in document order
        if a.get(path) != b.get(path)
    ]


def run_case(python: str, case: str, command: str) -> dict[str, Any]:
    argv, env = command_line(python, case, command)
    print(f"{case}.{command}: {shown(argv, env)}", flush=True)
    start = time.perf_counter()
    done = subprocess.run(
        argv, cwd=ROOT, env={**os.environ, **env}, capture_output=True, text=True, timeout=900
    )
    print(f"  {time.perf_counter() - start:.1f} s", flush=True)
    if done.returncode != 0:
        sys.exit(f"{case}.{command} exited {done.returncode}:\n{done.stderr}")
    return normalised(json.loads(done.stdout), command)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("action", choices=["save", "compare"])
    parser.add_argument("dir", type=Path)
    parser.add_argument(
        "--only",
        action="append",
        choices=list(CASES),
        metavar="CASE",
        help=f"run only this case (repeatable): {', '.join(CASES)}",
    )
    parser.add_argument(
        "--python",
        default=sys.executable,
        help="the interpreter whose abcrl runs (default: this one)",
    )
    opts = parser.parse_args()
    print(f"command: {shlex.join([sys.executable, *sys.argv])}")
    if opts.action == "save":
        opts.dir.mkdir(parents=True, exist_ok=True)
    differ = []
    for case in opts.only or CASES:
        for command in COMMANDS:
            now = run_case(opts.python, case, command)
            file = opts.dir / f"{case}.{command}.json"
            if opts.action == "save":
                file.write_text(json.dumps(now, indent=1) + "\n")
                continue
            if file.exists():
                found = differences(json.loads(file.read_text()), now)
            else:
                found = [f"no saved result {file}"]
            print(f"  {'same' if not found else 'DIFFERENT'}")
            for line in found:
                print(f"    {line}")
            if found:
                differ.append(f"{case}.{command}")
    if opts.action == "compare":
        print(f"differ: {', '.join(differ)}" if differ else "all same")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
