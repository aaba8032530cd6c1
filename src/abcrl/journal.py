"""The coordinator's journal: every job's spec and every ticket result, in SQLite.

A coordinator that crashes loses nothing it has recorded: ``abcrl run
--resume JOB_ID`` rebuilds the job from its row, preloads the journaled
tickets into the ledger, and leases out only the rest. Each block of results
is one transaction (WAL mode), so a kill leaves whole blocks or none. Only
numbers, JSON and our own msgpack job spec are stored; nothing is unpickled.
"""

from __future__ import annotations

import json
import os
import random
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from abcrl.tickets import TicketResults

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    created REAL NOT NULL,
    spec BLOB NOT NULL,      -- the job_spec message the samplers fetch (msgpack)
    run TEXT NOT NULL,       -- JSON: env, settings, data file: enough to start it again
    n_params INTEGER NOT NULL,
    finished REAL,
    result TEXT              -- JSON result once the whole run finished
);
CREATE TABLE IF NOT EXISTS tickets (
    job TEXT NOT NULL REFERENCES jobs(id),
    k INTEGER NOT NULL,
    theta BLOB NOT NULL,     -- n_params little-endian float64
    utility REAL NOT NULL,
    distance REAL NOT NULL,
    complete INTEGER NOT NULL,
    PRIMARY KEY (job, k)
) WITHOUT ROWID;
"""


class JournalError(RuntimeError):
    """The journal cannot be opened, or has no such job."""


def default_path() -> Path:
    """``$ABCRL_JOURNAL``, else ``$XDG_STATE_HOME/abcrl/journal.sqlite``."""
    if os.environ.get("ABCRL_JOURNAL"):
        return Path(os.environ["ABCRL_JOURNAL"])
    state = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(state) / "abcrl" / "journal.sqlite"


@dataclass
class JournaledJob:
    id: str
    spec: bytes
    run: dict
    finished: bool
    result: dict | None
    results: TicketResults  # the journaled tickets, in order


def _open(path: Path, patience: float = 30.0) -> sqlite3.Connection:
    """Connect, switch to WAL and create the tables, retrying while others do the same.

    Several coordinators may open one journal at the same moment. Switching a
    new file to WAL needs an exclusive lock, and SQLite answers a contended
    upgrade with an immediate "database is locked" (its busy handler would
    deadlock), so the whole sequence is retried with jitter until ``patience``
    runs out.
    """
    deadline = time.monotonic() + patience
    rng = random.Random()
    while True:
        db = sqlite3.connect(path, isolation_level=None, check_same_thread=False, timeout=patience)
        try:
            db.execute(f"PRAGMA busy_timeout = {int(patience * 1000)}")
            db.execute("PRAGMA journal_mode=WAL")
            db.execute("PRAGMA synchronous=NORMAL")
            db.executescript(_SCHEMA)
            return db
        except sqlite3.OperationalError as exc:
            db.close()
            contended = "locked" in str(exc) or "busy" in str(exc)
            if not contended or time.monotonic() > deadline:
                raise
            time.sleep(rng.uniform(0.01, 0.1))


class Journal:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._db = _open(self.path)
        except (OSError, sqlite3.Error) as exc:
            raise JournalError(f"cannot open the journal {str(self.path)!r}: {exc}") from None

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> Journal:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self, job_id: str, spec: bytes, run: dict, n_params: int) -> None:
        self._db.execute(
            "INSERT OR IGNORE INTO jobs (id, created, spec, run, n_params) VALUES (?, ?, ?, ?, ?)",
            (job_id, time.time(), spec, json.dumps(run), n_params),
        )

    def add(self, job_id: str, res: TicketResults) -> None:
        """One block's new results, in one transaction."""
        rows = [
            (job_id, int(k), np.asarray(th, "<f8").tobytes(), float(u), float(d), int(c))
            for k, th, u, d, c in zip(
                res.ticket, res.theta, res.utility, res.distance, res.complete, strict=True
            )
        ]
        with self._db:
            self._db.execute("BEGIN IMMEDIATE")
            self._db.executemany("INSERT OR IGNORE INTO tickets VALUES (?, ?, ?, ?, ?, ?)", rows)

    def finish(self, job_id: str, result: dict) -> None:
        self._db.execute(
            "UPDATE jobs SET finished = ?, result = ? WHERE id = ?",
            (time.time(), json.dumps(result), job_id),
        )

    def jobs(self) -> list[dict]:
        """Every job, newest first: id, created, finished, tickets journaled, env."""
        cur = self._db.execute(
            "SELECT j.id, j.created, j.finished, j.run, "
            "(SELECT COUNT(*) FROM tickets t WHERE t.job = j.id) "
            "FROM jobs j ORDER BY j.created DESC"
        )
        return [
            {"id": i, "created": c, "finished": f, "env": json.loads(r).get("env"), "tickets": n}
            for i, c, f, r, n in cur
        ]

    def load(self, job_id: str) -> JournaledJob:
        row = self._db.execute(
            "SELECT spec, run, n_params, finished, result FROM jobs WHERE id = ?", (job_id,)
        ).fetchone()
        if row is None:
            raise JournalError(f"no job {job_id!r} in the journal {str(self.path)!r}")
        spec, run, p, finished, result = row
        rows = self._db.execute(
            "SELECT k, theta, utility, distance, complete FROM tickets WHERE job = ? ORDER BY k",
            (job_id,),
        ).fetchall()
        n = len(rows)
        theta = np.zeros((n, p))
        for i, r in enumerate(rows):
            theta[i] = np.frombuffer(r[1], "<f8", count=p)
        return JournaledJob(
            id=job_id,
            spec=bytes(spec),
            run=json.loads(run),
            finished=finished is not None,
            result=json.loads(result) if result else None,
            results=TicketResults(
                np.array([r[0] for r in rows], dtype=np.int64),
                theta,
                np.array([r[2] for r in rows], dtype=np.float64),
                np.array([r[3] for r in rows], dtype=np.float64),
                np.array([bool(r[4]) for r in rows], dtype=bool),
            ),
        )
