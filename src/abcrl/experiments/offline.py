"""The paper's offline experiment (Fig. 3, docs/algorithm.md): many independent runs, summarised.

A run is one :func:`abcrl.sequential.solve` with its own seed, derived from
(experiment seed, N_dat, run) only, so any subset of runs can be redone or
resumed and gives the same rows. Rows are appended to ``runs.csv`` as they
finish; a restarted experiment skips the rows already there.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import signal
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from abcrl import envs
from abcrl.code_id import code_id
from abcrl.experiments.paper import paper_value
from abcrl.files import atomic
from abcrl.fqi import FqiSettings
from abcrl.limits import check_experiment_size
from abcrl.lspi import LspiSettings
from abcrl.rejection import AbcSettings
from abcrl.seeding import check_seed
from abcrl.sequential import SolveSettings, solve
from abcrl.smc import SmcSettings
from abcrl.statistics import SUMMARY_STATISTICS
from abcrl.value_iteration import GridSettings

METHODS = ("abc_lspi", "lspi", "random")
COLUMNS = (
    "env",
    "statistic",
    "n_dat",
    "run",
    "seed",
    "abc_lspi",
    "lspi",
    "random",
    "ticket",
    "epsilon",
    "rounds",
    "tickets_simulated",
    "distance",
    "theta",
    "seconds_abc_lspi",
    "seconds_lspi",
    "seconds_total",
)


def run_seed(experiment_seed: int, n_dat: int, run: int) -> int:
    """A 63-bit seed that depends on (experiment seed, N_dat, run) only."""
    ss = np.random.SeedSequence([experiment_seed, n_dat, run])
    return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))


@dataclass(frozen=True)
class RunKey:
    env: str
    statistic: str
    n_dat: int
    run: int


def row_from_result(key: RunKey, seed: int, result: dict) -> dict:
    s = result["seconds"]
    return {
        "env": key.env,
        "statistic": key.statistic,
        "n_dat": key.n_dat,
        "run": key.run,
        "seed": seed,
        **{m: result["values"][m] for m in METHODS},
        "ticket": result["accepted"]["ticket"],
        "epsilon": result["epsilon"],
        "rounds": result["rounds"],
        "tickets_simulated": result["tickets_simulated"],
        "distance": result["accepted"]["distance"],
        "theta": json.dumps(result["accepted"]["theta"]),
        "seconds_abc_lspi": s["data"] + s["abc"] + s["planning"],
        "seconds_lspi": s["lspi"],
        "seconds_total": s["total"],
    }


class RunsFile:
    """``runs.csv``: one row per finished run, appended and flushed as it comes."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.done: dict[RunKey, dict] = {}
        if path.exists():
            _cut_torn_line(path)
            with path.open(newline="") as f:
                for row in csv.DictReader(f):
                    try:
                        key = RunKey(
                            row["env"], row["statistic"], int(row["n_dat"]), int(row["run"])
                        )
                        self.done[key] = _typed(row)
                    except (KeyError, ValueError):
                        continue  # a torn last line from an interrupted write
        self._f = path.open("a", newline="")
        self._w = csv.DictWriter(self._f, fieldnames=COLUMNS)
        if path.stat().st_size == 0:
            self._w.writeheader()
            self._f.flush()

    def add(self, row: dict) -> None:
        self._w.writerow(row)
        self._f.flush()
        os.fsync(self._f.fileno())
        self.done[RunKey(row["env"], row["statistic"], row["n_dat"], row["run"])] = row

    def close(self) -> None:
        self._f.close()


def _cut_torn_line(path: Path) -> None:
    """Drop a last line an interrupted append left without its newline.

    Otherwise the next row would be glued onto it and lost with it.
    """
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        with path.open("r+b") as f:
            f.truncate(data.rfind(b"\n") + 1)


def _typed(row: dict) -> dict:
    out = dict(row)
    for k in ("n_dat", "run", "seed", "ticket", "rounds", "tickets_simulated"):
        out[k] = int(row[k])
    for k in (
        "abc_lspi",
        "lspi",
        "random",
        "epsilon",
        "distance",
        "seconds_abc_lspi",
        "seconds_lspi",
        "seconds_total",
    ):
        out[k] = float(row[k])
        if not math.isfinite(out[k]):
            raise ValueError(k)
    return out


def bootstrap_ci(
    values: Sequence[float], *, resamples: int = 1000, level: float = 0.95, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean (the paper: 10³ resamples, 95 %)."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 1:
        return float(x[0]), float(x[0])
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, (resamples, x.size))].mean(axis=1)
    a = (1.0 - level) / 2.0
    return float(np.quantile(means, a)), float(np.quantile(means, 1.0 - a))


def summarise(rows: Iterable[dict]) -> list[dict]:
    """summary.json: per (env, statistic, N_dat, method) mean and 95 % bootstrap CI."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["env"], r["statistic"], int(r["n_dat"])), []).append(r)
    out = []
    for (env, stat, n_dat), rs in sorted(groups.items()):
        for method in METHODS:
            vals = [float(r[method]) for r in rs]
            lo, hi = bootstrap_ci(vals)
            secs = (
                [
                    float(r["seconds_abc_lspi"] if method == "abc_lspi" else r["seconds_lspi"])
                    for r in rs
                ]
                if method != "random"
                else [0.0]
            )
            out.append(
                {
                    "env": env,
                    "statistic": stat,
                    "n_dat": n_dat,
                    "method": method,
                    "mean": float(np.mean(vals)),
                    "ci_low": lo,
                    "ci_high": hi,
                    "runs": len(rs),
                    "seconds_mean": float(np.mean(secs)),
                    "paper": paper_value(env, method, n_dat),
                }
            )
    return out


# -- running ------------------------------------------------------------------


def run_settings(statistic: str, n_dat: int, seed: int, options: dict):
    """One run's SolveSettings from the experiment's options (ValueError: a field or a limit)."""
    abc = AbcSettings(**options.get("abc", {}))
    lspi = LspiSettings(**options.get("lspi", {}))
    grid = GridSettings(**options.get("grid", {}))
    smc = SmcSettings(**options.get("smc", {}))
    fqi = FqiSettings(**options.get("fqi", {}))
    rest = {k: v for k, v in options.items() if k not in ("abc", "lspi", "grid", "smc", "fqi")}
    if statistic not in SUMMARY_STATISTICS:  # the stride is the features and ends runs'
        rest.pop("feature_stride", None)
    return SolveSettings(
        n_dat=n_dat, seed=seed, statistic=statistic, abc=abc, lspi=lspi, grid=grid, smc=smc,
        fqi=fqi, **rest,
    )


def check_experiment(
    *, env: str, statistics: Sequence[str], n_dats: Sequence[int], runs: int, seed: int,
    options: dict,
) -> None:  # fmt: skip
    """Raise ValueError, before any run starts, if a run's settings or the run count is
    refused, or the planner cannot plan in ``env``."""
    check_seed(seed)
    check_experiment_size(statistics=len(statistics), n_dats=len(n_dats), runs=runs)
    sim = envs.make(env)
    for st in statistics:
        for n in n_dats:
            run_settings(st, n, 0, options).check_planning(sim)


#: A solver backend: one run's answer for (simulator, settings), as solve() gives it.
#: It must pickle (runs go to a process pool); abcrl.services.coordinator.api's
#: ClusterSolver runs each on a cluster.
Solver = Callable[[object, object], dict]


def _one_run(
    env: str,
    statistic: str,
    n_dat: int,
    run: int,
    seed: int,
    options: dict,
    solver: Solver | None = None,
) -> dict:
    """In a worker process: one whole solve(), or the same through ``solver``."""
    settings = run_settings(statistic, n_dat, seed, options)
    result = (solve if solver is None else solver)(envs.make(env), settings)
    return row_from_result(RunKey(env, statistic, n_dat, run), seed, result)


class OtherSetup(ValueError):
    """``out`` holds runs of another experiment (other options or seed): not reused."""


def check_same_setup(out: Path, *, env: str, seed: int, options: dict) -> None:
    """Record the experiment's setup in ``out/experiment.json``; refuse a different one.

    runs.csv is keyed by (env, statistic, N_dat, run) only, so a rerun with
    other options, or other code (abcrl.code_id), would otherwise take the old rows
    as its own. More runs, N_dat values or statistics of the same setup extend the
    folder.
    """
    path = out / "experiment.json"
    setup = json.loads(json.dumps({"env": env, "seed": seed, "options": options,
                                   "code": code_id()}))  # fmt: skip
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except ValueError:
            raise OtherSetup(f"{path}: not JSON; remove it, or use another --out") from None
        if old.get("code") != setup["code"]:  # its rows are another code's numbers
            raise OtherSetup(
                f"{out} holds runs of abcrl code {old.get('code', '(before code ids)')}, this "
                f"is {setup['code']}: their numbers would mix with this code's; give another --out"
            )
        if old.get("seed") != setup["seed"] or old.get("options") != setup["options"]:
            raise OtherSetup(
                f"{out} holds runs with seed {old.get('seed')} and options {old.get('options')}, "
                f"not seed {seed} and {options}: give another --out, or the same options"
            )
        return
    runs = out / "runs.csv"
    if runs.exists() and len(runs.read_text().splitlines()) > 1:
        raise OtherSetup(  # e.g. docs/results' folders, from before experiment.json
            f"{out} holds runs.csv but no experiment.json: its runs' code and options are "
            "not recorded, and their numbers would mix with this code's; give another --out"
        )
    atomic.write_text(path, json.dumps(setup, indent=1))


def run_offline(
    *,
    env: str,
    statistics: Sequence[str],
    n_dats: Sequence[int],
    runs: int,
    seed: int,
    out: Path,
    workers: int,
    options: dict,
    progress=None,
    solver: Solver | None = None,
) -> list[dict]:
    """Every (statistic, N_dat, run) not yet in ``out/runs.csv``, spread over worker processes.

    With a ``solver`` backend (e.g. a cluster's) each run goes through it; the
    answers are the same either way.
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    check_experiment(
        env=env, statistics=statistics, n_dats=n_dats, runs=runs, seed=seed, options=options
    )
    out.mkdir(parents=True, exist_ok=True)
    check_same_setup(out, env=env, seed=seed, options=options)
    book = RunsFile(out / "runs.csv")
    todo = [RunKey(env, st, n, r) for st in statistics for n in n_dats for r in range(runs)]
    mine = set(todo)
    pending = [k for k in todo if k not in book.done]
    total, finished = len(todo), len(todo) - len(pending)
    if progress:
        progress(finished, total)
    try:
        # Interleave N_dat values so early results cover the whole curve.
        pending.sort(key=lambda k: (k.run, k.statistic, k.n_dat))
        ctx = multiprocessing.get_context("spawn")
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):  # inherited by the workers
            os.environ.setdefault(var, "1")
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            try:
                with _sigint_blocked():  # the workers start so: a Ctrl-C is the parent's alone
                    futures = [
                        pool.submit(
                            _one_run,
                            k.env,
                            k.statistic,
                            k.n_dat,
                            k.run,
                            run_seed(seed, k.n_dat, k.run),
                            options,
                            solver,
                        )
                        for k in pending
                    ]
                for fut in as_completed(futures):
                    book.add(fut.result())
                    finished += 1
                    if progress:
                        progress(finished, total)
            except KeyboardInterrupt:  # the finished runs are in runs.csv; the rest stop
                _stop_workers(pool)
                raise
    finally:
        book.close()
    return [row for key, row in book.done.items() if key in mine]


def write_summary(out: Path, rows: list[dict]) -> list[dict]:
    summary = summarise(rows)
    atomic.write_text(out / "summary.json", json.dumps(summary, indent=1))
    return summary


@contextlib.contextmanager
def _sigint_blocked() -> Iterator[None]:
    """SIGINT blocked while worker processes (and the pool's thread) start, which keep it
    blocked: a terminal's Ctrl-C reaches the whole process group, and workers caught by
    it as they started printed their tracebacks. The parent's comes when this ends, and
    the parent stops the workers itself."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def _stop_workers(pool) -> None:
    """End a pool's worker processes now: ProcessPoolExecutor has no terminate, and its
    shutdown waits for the runs they are on."""
    running = list(getattr(pool, "_processes", {}).values())  # the executor's own table
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in running:
        proc.terminate()
