"""The coordinator's journal: every job's spec and every ticket result, in SQLite.

A coordinator that crashes loses nothing it has recorded: ``abcrl run
--resume JOB_ID`` rebuilds the job from its row, preloads the journaled
tickets into the ledger, and leases out only the rest. Each block of results
is one transaction (WAL mode), so a kill leaves whole blocks or none. Only
numbers, JSON and our own msgpack job spec are stored; nothing is unpickled.

Every ticket row carries a checksum, verified when a job is loaded, and a
resumed job recomputes a sample of its journaled tickets before it trusts
them (:func:`abcrl.files.resume.check_resumable`). One coordinator at a time runs a job: it
holds the job's row in ``locks`` (pid, host, process start time) until it
finishes or exits. A full disk pauses journaling with one warning instead of
ending the job; what was journaled stays resumable.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import random
import socket
import sqlite3
import struct
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from abcrl.tickets import TicketResults

#: PRAGMA user_version of the journals this abcrl writes. Version 0 (no
#: checksums, no locks) is upgraded in place; a newer one is refused.
SCHEMA_VERSION = 1

_SCHEMA = [
    """CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    created REAL NOT NULL,
    spec BLOB NOT NULL,      -- the job_spec message the samplers fetch (msgpack)
    run TEXT NOT NULL,       -- JSON: env, settings, data file: enough to start it again
    n_params INTEGER NOT NULL,
    finished REAL,
    result TEXT              -- JSON result once the whole run finished
)""",
    """CREATE TABLE IF NOT EXISTS tickets (
    job TEXT NOT NULL REFERENCES jobs(id),
    k INTEGER NOT NULL,
    theta BLOB NOT NULL,     -- n_params little-endian float64
    utility REAL NOT NULL,
    distance REAL NOT NULL,
    complete INTEGER NOT NULL,
    checksum BLOB,           -- _checksum of the row (NULL: journaled before version 1)
    PRIMARY KEY (job, k)
) WITHOUT ROWID""",
    """CREATE TABLE IF NOT EXISTS locks (
    job TEXT PRIMARY KEY,    -- held by the one coordinator running the job
    pid INTEGER NOT NULL,
    host TEXT NOT NULL,
    started TEXT NOT NULL,   -- the process's start time (a reused pid is not its owner)
    since REAL NOT NULL
)""",
]


class JournalError(RuntimeError):
    """The journal cannot be opened or read, has no such job, or the job cannot be resumed."""


class JobLocked(JournalError):
    """Another live coordinator is running this job."""

    def __init__(self, job_id: str, pid: int, host: str) -> None:
        super().__init__(
            f"job {job_id} is being run by another coordinator (pid {pid} on {host}); "
            "wait for it to finish, or stop it first"
        )
        self.pid, self.host = pid, host


def _checksum(job_id: str, k: int, theta: bytes, utility: float, distance: float, c: int) -> bytes:
    """What a row must hash to: a damaged or edited ticket is noticed on load."""
    h = hashlib.sha256(f"{job_id}\0{k}\0".encode())
    h.update(theta)
    h.update(struct.pack("<ddB", utility, distance, 1 if c else 0))
    return h.digest()[:16]


def _process_start(pid: int) -> str | None:
    """The kernel's start time of ``pid`` (Linux /proc), or None if there is no such process."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return None
    except OSError:  # no /proc here: whether it exists is all we can know
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return None
        except PermissionError:
            pass
        return "?"
    return stat.rsplit(")", 1)[1].split()[19]


def _owner() -> tuple[int, str, str]:
    pid = os.getpid()
    return pid, socket.gethostname(), _process_start(pid) or "?"


def _warn(text: str) -> None:
    print(f"abcrl: {text}", file=sys.stderr, flush=True)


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
            _upgrade(db, path)
            return db
        except sqlite3.OperationalError as exc:
            db.close()
            contended = "locked" in str(exc) or "busy" in str(exc)
            if not contended or time.monotonic() > deadline:
                raise
            time.sleep(rng.uniform(0.01, 0.1))
        except BaseException:
            db.close()
            raise


def _open_read_only(path: Path) -> sqlite3.Connection:
    """Connect without writing; JournalError unless it is an abcrl journal this abcrl reads."""
    db = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True, check_same_thread=False)
    try:
        (version,) = db.execute("PRAGMA user_version").fetchone()
        tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if version > SCHEMA_VERSION:
            raise JournalError(
                f"the journal {str(path)!r} has schema version {version}, written by a newer "
                f"abcrl; this one reads versions 0 to {SCHEMA_VERSION}"
            )
        if not {"jobs", "tickets"} <= tables:
            raise JournalError(
                f"{str(path)!r} is not an abcrl journal (no jobs and tickets tables)"
            )
        if "locks" not in tables:  # version 0: jobs() joins locks
            db.execute("CREATE TEMP TABLE locks (job TEXT, pid INTEGER, host TEXT, started TEXT)")
    except BaseException:
        db.close()
        raise
    return db


def _upgrade(db: sqlite3.Connection, path: Path) -> None:
    """Create the tables, or bring a version-0 journal to SCHEMA_VERSION; refuse newer ones."""
    (version,) = db.execute("PRAGMA user_version").fetchone()
    if version == SCHEMA_VERSION:
        return
    db.execute("BEGIN IMMEDIATE")
    try:
        (version,) = db.execute("PRAGMA user_version").fetchone()  # another one may have done it
        if version > SCHEMA_VERSION:
            raise JournalError(
                f"the journal {str(path)!r} has schema version {version}, written by a newer "
                f"abcrl; this one reads versions 0 to {SCHEMA_VERSION}"
            )
        if version < SCHEMA_VERSION:
            columns = {r[1] for r in db.execute("PRAGMA table_info(tickets)")}
            if columns and "checksum" not in columns:
                db.execute("ALTER TABLE tickets ADD COLUMN checksum BLOB")
            for statement in _SCHEMA:
                db.execute(statement)
            db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
        db.execute("COMMIT")
    except BaseException:
        if db.in_transaction:
            db.execute("ROLLBACK")
        raise


class Journal:
    """One connection to a journal file; see the module docstring."""

    def __init__(
        self,
        path: str | Path,
        warn: Callable[[str], None] = _warn,
        *,
        pause_on_error: bool = True,
        read_only: bool = False,
    ) -> None:
        """``pause_on_error`` False: a failed write raises (a copy that must be whole).
        ``read_only``: only an existing abcrl journal, never created, upgraded or written
        (what a listing needs: any other file is refused, untouched)."""
        self.path = Path(path)
        self._warn = warn
        self._pause_on_error = pause_on_error
        #: Set when a write failed (a full disk): nothing more is journaled, the job goes on.
        self.paused: str | None = None
        self._locks: set[str] = set()
        try:
            if read_only:
                self._db = _open_read_only(self.path)
                return
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._db = _open(self.path)
        except (OSError, sqlite3.Error) as exc:
            raise JournalError(f"cannot open the journal {str(self.path)!r}: {exc}") from None

    def close(self) -> None:
        """Release this coordinator's locks (best effort) and close."""
        for job_id in list(self._locks):
            with contextlib.suppress(sqlite3.Error):
                self.unlock(job_id)
        self._db.close()

    def __enter__(self) -> Journal:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @contextlib.contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        self._db.execute("BEGIN IMMEDIATE")
        try:
            yield self._db
            self._db.execute("COMMIT")
        except BaseException:
            if self._db.in_transaction:
                self._db.execute("ROLLBACK")
            raise

    def _write(self, what: str, job_id: str, fn: Callable[[sqlite3.Connection], None]) -> None:
        """Run ``fn`` in a transaction; a failing disk pauses journaling instead of the job."""
        if self.paused:
            return
        try:
            with self._transaction() as db:
                fn(db)
        except JournalError:
            raise
        except sqlite3.Error as exc:  # disk full, I/O error, read-only file system, …
            if not self._pause_on_error:
                raise
            self.paused = str(exc)
            self._warn(
                f"journal {self.path}: {what} failed ({exc}); journaling paused, the job goes "
                f"on (what was journaled stays resumable: abcrl run --resume {job_id})"
            )

    def _take_lock(self, db: sqlite3.Connection, job_id: str) -> None:
        """Inside a transaction: make this process the job's coordinator, or raise JobLocked."""
        pid, host, started = _owner()
        row = db.execute("SELECT pid, host, started FROM locks WHERE job = ?", (job_id,)).fetchone()
        if row is not None and tuple(row) != (pid, host, started) and _lock_alive(*row):
            raise JobLocked(job_id, int(row[0]), str(row[1]))
        db.execute(
            "INSERT OR REPLACE INTO locks (job, pid, host, started, since) VALUES (?, ?, ?, ?, ?)",
            (job_id, pid, host, started, time.time()),
        )
        self._locks.add(job_id)

    def lock(self, job_id: str) -> None:
        """Become the one coordinator of ``job_id``; a lock left by a dead process is taken over.

        Raises JobLocked while another live process holds it (a process on
        another host is taken to be alive: its pid cannot be checked here).
        """
        try:
            with self._transaction() as db:
                self._take_lock(db, job_id)
        except sqlite3.Error as exc:
            msg = f"the journal {str(self.path)!r}: cannot lock {job_id}: {exc}"
            raise JournalError(msg) from None

    def unlock(self, job_id: str) -> None:
        pid, host, started = _owner()
        self._locks.discard(job_id)
        self._db.execute(
            "DELETE FROM locks WHERE job = ? AND pid = ? AND host = ? AND started = ?",
            (job_id, pid, host, started),
        )

    def start(self, job_id: str, spec: bytes, run: dict, n_params: int) -> None:
        """Record a new job and take its lock, in one transaction."""

        def insert(db: sqlite3.Connection) -> None:
            db.execute(
                "INSERT OR IGNORE INTO jobs (id, created, spec, run, n_params) "
                "VALUES (?, ?, ?, ?, ?)",
                (job_id, time.time(), spec, json.dumps(run), n_params),
            )
            self._take_lock(db, job_id)

        self._write("recording the job", job_id, insert)

    def add(self, job_id: str, res: TicketResults) -> None:
        """One block's new results, in one transaction (nothing, once journaling is paused)."""
        rows = []
        for k, th, u, d, c in zip(
            res.ticket, res.theta, res.utility, res.distance, res.complete, strict=True
        ):
            k, th, u, d, c = int(k), np.asarray(th, "<f8").tobytes(), float(u), float(d), int(c)
            rows.append((job_id, k, th, u, d, c, _checksum(job_id, k, th, u, d, c)))
        self._write(
            "journaling a block of tickets",
            job_id,
            lambda db: db.executemany(
                "INSERT OR IGNORE INTO tickets VALUES (?, ?, ?, ?, ?, ?, ?)", rows
            ),
        )

    def finish(self, job_id: str, result: dict) -> None:
        """Store the result and release the job's lock."""

        def update(db: sqlite3.Connection) -> None:
            db.execute(
                "UPDATE jobs SET finished = ?, result = ? WHERE id = ?",
                (time.time(), json.dumps(result), job_id),
            )

        self._write("storing the result", job_id, update)
        with contextlib.suppress(sqlite3.Error):
            self.unlock(job_id)

    def jobs(self) -> list[dict]:
        """Every job, newest first: id, created, finished, tickets journaled, env, engine,
        and the live coordinator holding it (``running``: "pid@host", or None)."""
        try:
            cur = self._db.execute(
                "SELECT j.id, j.created, j.finished, j.run, "
                "(SELECT COUNT(*) FROM tickets t WHERE t.job = j.id), "
                "l.pid, l.host, l.started "
                "FROM jobs j LEFT JOIN locks l ON l.job = j.id ORDER BY j.created DESC"
            )
            return [
                {"id": i, "created": c, "finished": f, **_env_and_engine(r), "tickets": n,
                 "running": _holder(pid, host, started)}
                for i, c, f, r, n, pid, host, started in cur.fetchall()
            ]  # fmt: skip
        except sqlite3.DatabaseError as exc:
            raise JournalError(f"the journal {str(self.path)!r} is unreadable: {exc}") from None

    def result(self, job_id: str) -> dict | None:
        """A finished job's result (None while unfinished)."""
        try:
            row = self._db.execute("SELECT result FROM jobs WHERE id = ?", (job_id,)).fetchone()
            return None if row is None or row[0] is None else json.loads(row[0])
        except (sqlite3.DatabaseError, ValueError) as exc:
            raise JournalError(f"job {job_id}: its journaled result is unreadable: {exc}") from None

    def spec(self, job_id: str) -> bytes | None:
        """A job's encoded spec, without its tickets (None: no such job)."""
        try:
            row = self._db.execute("SELECT spec FROM jobs WHERE id = ?", (job_id,)).fetchone()
        except sqlite3.DatabaseError as exc:
            raise JournalError(f"job {job_id}: its journaled spec is unreadable: {exc}") from None
        return None if row is None else bytes(row[0])

    def load(self, job_id: str) -> JournaledJob:
        """The job and its tickets, every row checked; JournalError (one line) if any is bad."""
        try:
            row = self._db.execute(
                "SELECT spec, run, n_params, finished, result FROM jobs WHERE id = ?", (job_id,)
            ).fetchone()
            if row is None:
                raise JournalError(f"no job {job_id!r} in the journal {str(self.path)!r}")
            rows = self._db.execute(
                "SELECT k, theta, utility, distance, complete, checksum FROM tickets "
                "WHERE job = ? ORDER BY k",
                (job_id,),
            ).fetchall()
        except sqlite3.DatabaseError as exc:
            why = str(exc).split(" with text ")[0]  # not the undecodable bytes themselves
            raise JournalError(
                f"the journal {str(self.path)!r} is damaged ({why}); job {job_id} cannot be "
                "resumed from it"
            ) from None
        spec, run, p, finished, result = row
        bad = f"job {job_id} in the journal {str(self.path)!r}"
        try:
            run = json.loads(run)
            result = json.loads(result) if result else None
        except (TypeError, ValueError) as exc:
            raise JournalError(f"{bad}: its run record is not JSON ({exc})") from None
        if not isinstance(run, dict) or not isinstance(p, int) or p < 1:
            raise JournalError(f"{bad}: its run record or parameter count is malformed")
        if not isinstance(spec, bytes):
            raise JournalError(f"{bad}: its job spec is not a blob")
        return JournaledJob(
            id=job_id,
            spec=spec,
            run=run,
            finished=finished is not None,
            result=result,
            results=_checked_tickets(rows, job_id, p, bad),
        )


def _lock_alive(pid, host, started) -> bool:
    """Whether a lock's holder may still run: a process on another host is taken to be
    alive (its pid cannot be checked here); one here, only while that pid is still it."""
    return host != socket.gethostname() or _process_start(int(pid)) == started


def _holder(pid, host, started) -> str | None:
    """"pid@host" of a lock's live holder; None for no lock or one left by a dead process."""
    return f"{pid}@{host}" if pid is not None and _lock_alive(pid, host, started) else None


def _env_and_engine(run: str) -> dict[str, object]:
    """``env`` and ``engine`` of a job's run record, read once (None where unreadable; a
    job journaled before engines were a setting ran the reference)."""
    try:
        record = json.loads(run)
        env, settings = record.get("env"), record.get("settings")
    except (TypeError, ValueError, AttributeError):
        return {"env": None, "engine": None}
    engine = settings.get("engine", "reference") if isinstance(settings, dict) else None
    return {"env": env, "engine": engine}


def _checked_tickets(rows: list, job_id: str, p: int, bad: str) -> TicketResults:
    """The rows as arrays, after checking each one's types, θ length and checksum."""
    n = len(rows)
    ticket = np.zeros(n, dtype=np.int64)
    theta = np.zeros((n, p))
    utility, distance = np.zeros(n), np.zeros(n)
    complete = np.zeros(n, dtype=bool)
    for i, (k, th, u, d, c, checksum) in enumerate(rows):
        if not (isinstance(k, int) and isinstance(th, bytes) and isinstance(c, int)):
            raise JournalError(f"{bad}: ticket row {i} is malformed")
        if not (isinstance(u, float) and isinstance(d, float)):
            raise JournalError(f"{bad}: ticket {k}: utility and distance must be numbers")
        if len(th) != 8 * p:
            raise JournalError(
                f"{bad}: ticket {k}: θ is {len(th)} bytes, not {8 * p} ({p} float64)"
            )
        if checksum is not None and checksum != _checksum(job_id, k, th, u, d, c):
            raise JournalError(
                f"{bad}: ticket {k} does not match its checksum (the journal was damaged or "
                "edited); it cannot be resumed"
            )
        ticket[i], utility[i], distance[i], complete[i] = k, u, d, bool(c)
        theta[i] = np.frombuffer(th, "<f8")
    return TicketResults(ticket, theta, utility, distance, complete)
