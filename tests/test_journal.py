"""The journal shared by several coordinators: opening races, and rows kept whole."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import socket
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cluster import LONG_JOB, Cluster, fill

from abcrl.files.journal import Journal
from abcrl.tickets import TicketResults


def _open_and_write(path: str, job: str, barrier) -> str:
    """One coordinator: wait for the others, then open the journal and journal a block."""
    barrier.wait()
    try:
        with Journal(path) as journal:
            journal.start(job, b"spec", {"env": "toy"}, n_params=2)
            k = np.arange(5, dtype=np.int64)
            journal.add(job, TicketResults(k, np.ones((5, 2)), k * 1.0, k * 0.5, k >= 0))
        return "ok"
    except Exception as exc:  # reported to the parent, which shows it
        return f"{type(exc).__name__}: {exc}"


def test_coordinators_opening_a_new_journal_at_once_all_get_in(tmp_path):
    """Switching a fresh file to WAL races; every one of six processes must still open it."""
    ctx = mp.get_context("spawn")
    workers = 6
    with ctx.Manager() as manager, ctx.Pool(workers) as pool:
        barrier = manager.Barrier(workers)  # cyclic: one per trial
        for trial in range(8):
            path = str(tmp_path / f"journal-{trial}.sqlite")
            jobs = [f"job-{i}" for i in range(workers)]
            out = pool.starmap(_open_and_write, [(path, j, barrier) for j in jobs])
            assert out == ["ok"] * workers, out
            with Journal(path) as journal:
                listed = {row["id"]: row["tickets"] for row in journal.jobs()}
                assert listed == {j: 5 for j in jobs}
                np.testing.assert_array_equal(
                    journal.load(jobs[0]).results.distance, np.arange(5) * 0.5
                )


def test_a_block_journaled_twice_is_kept_once(tmp_path):
    """A late duplicate block (a resumed sampler) must not add or overwrite rows."""
    with Journal(tmp_path / "j.sqlite") as journal:
        journal.start("j", b"spec", {"env": "toy"}, n_params=1)
        k = np.arange(3, dtype=np.int64)
        journal.add("j", TicketResults(k, np.zeros((3, 1)), k * 1.0, k * 1.0, k >= 0))
        journal.add("j", TicketResults(k, np.ones((3, 1)), k * 9.0, k * 9.0, k >= 0))
        got = journal.load("j").results
    np.testing.assert_array_equal(got.distance, [0.0, 1.0, 2.0])
    np.testing.assert_array_equal(got.theta, np.zeros((3, 1)))


# -- resuming from a damaged, edited or foreign journal (real `abcrl run` processes) -------------

ABCRL = [sys.executable, "-m", "abcrl"]
#: About 1400 tickets over 7 rounds; a run takes a few seconds on one sampler.
SHORT_JOB = ["--env", "mountain-car", "--ndat", "10", "--statistic", "utility"]
SHORT_JOB += ["--epsilon", "0.001", "--nsam", "200", "--nrol", "300", "--eval-episodes", "50"]


def _run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([*ABCRL, "run", *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def interrupted(tmp_path_factory) -> tuple[Path, str, dict]:
    """A real run's journal made to look interrupted: unfinished, tickets from 1200 on missing."""
    path = tmp_path_factory.mktemp("base") / "journal.sqlite"
    proc = _run("--samplers", "1", "--json", "--journal", str(path), *SHORT_JOB)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    db = sqlite3.connect(path)
    with db:
        db.execute("UPDATE jobs SET finished = NULL, result = NULL")
        db.execute("DELETE FROM tickets WHERE k >= 1200")
    db.close()
    return path, result["job"], result


def _refit(db: sqlite3.Connection, job: str, k: int) -> None:
    """Give row ``k`` the checksum of its (edited) contents, as a careful forger would."""
    if "checksum" not in {r[1] for r in db.execute("PRAGMA table_info(tickets)")}:
        return  # a journal without checksums needs no forging
    from abcrl.files.journal import _checksum

    th, u, d, c = db.execute(
        "SELECT theta, utility, distance, complete FROM tickets WHERE job = ? AND k = ?", (job, k)
    ).fetchone()
    db.execute(
        "UPDATE tickets SET checksum = ? WHERE job = ? AND k = ?",
        (_checksum(job, k, th, u, d, c), job, k),
    )


def _edit(*statements: str, refit: int | None = None):
    def doctor(path: Path, job: str) -> None:
        db = sqlite3.connect(path)
        with db:
            for s in statements:
                db.execute(s.replace("JOB", job))
            if refit is not None:
                _refit(db, job, refit)
        db.close()

    return doctor


def _truncate(path: Path, job: str) -> None:
    with path.open("r+b") as f:
        f.truncate(path.stat().st_size // 2)


def _garble(path: Path, job: str) -> None:
    """Overwrite a page in the middle (the tickets' b-tree): the file still opens."""
    with path.open("r+b") as f:
        f.seek(path.stat().st_size // 2 // 4096 * 4096)
        f.write(b"\xa5" * 4096)


DAMAGE = {
    "truncated": (_truncate, "database disk image is malformed"),
    "garbled": (_garble, "is damaged (database disk image is malformed)"),
    "run JSON": (_edit("UPDATE jobs SET run = '{\"env\": '"), "its run record is not JSON"),
    "short θ": (_edit("UPDATE tickets SET theta = x'00000000' WHERE k = 5"), "θ is 4 bytes"),
    "ticket out of range": (
        _edit("UPDATE tickets SET k = 999999 WHERE k = 1199", refit=999999),
        "journaled ticket 999999 is outside the job's 0 … 5999",
    ),
    "another version's spec": (
        _edit("UPDATE jobs SET spec = CAST(spec || x'00' AS BLOB)"),
        "the journaled job spec differs",
    ),
    "edited distance": (
        _edit("UPDATE tickets SET distance = 0.0 WHERE k = 3"),
        "ticket 3 does not match its checksum",
    ),
    "edited distance, checksum forged": (
        _edit("UPDATE tickets SET distance = 0.0 WHERE k = 3", refit=3),
        "journaled ticket 3 differs from its recomputation",
    ),
    "newer schema": (_edit("PRAGMA user_version = 99"), "has schema version 99"),
}


def test_a_ticket_forged_into_the_models_kept_is_caught_however_many_are_kept():
    """ABC-SMC keeps its population (--accept K likewise): a row edited, checksum and all, to
    rank 7th of the distances joined the answer while only the 4 lowest were recomputed."""
    from abcrl import envs
    from abcrl.files.journal import JournaledJob, JournalError
    from abcrl.files.resume import check_resumable
    from abcrl.net.jobspec import job_to_wire
    from abcrl.net.messages import encode
    from abcrl.sequential import SolveSettings, ticket_job
    from abcrl.tickets import compute_tickets

    job = ticket_job(envs.make("pendulum"), 50.0, SolveSettings(n_dat=5, statistic="utility"))
    spec = encode("job_spec", job_to_wire("job-forged", job))
    res = compute_tickets(job, 0, 40)
    ranked = np.argsort(res.distance, kind="stable")
    forged = int(ranked[21])
    res.distance[forged] = (res.distance[ranked[5]] + res.distance[ranked[6]]) / 2
    held = JournaledJob("job-forged", spec, {}, False, None, res)
    check_resumable(held, job, spec, 1000, keeps=1)  # the 4 lowest and 4 at random miss it
    with pytest.raises(JournalError, match=f"journaled ticket {forged} differs"):
        check_resumable(held, job, spec, 1000, keeps=10)


@pytest.mark.parametrize("case", DAMAGE)
def test_resume_of_a_damaged_or_edited_journal_exits_2_with_one_line(interrupted, tmp_path, case):
    """Each damage is named in one line (exit 2), before any lease; none changes the answer."""
    base, job, _ = interrupted
    path = tmp_path / "journal.sqlite"
    shutil.copy(base, path)
    doctor, expected = DAMAGE[case]
    doctor(path, job)
    proc = _run("--resume", job, "--journal", str(path), "--samplers", "1", "--json")
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("abcrl run: "), proc.stderr[-2000:]
    assert expected in lines[0]


def test_an_intact_interrupted_journal_resumes_to_the_same_answer(interrupted, tmp_path):
    """The checks (checksums, recomputed sample, lock) pass on a journal nobody touched."""
    base, job, first = interrupted
    path = tmp_path / "journal.sqlite"
    shutil.copy(base, path)
    proc = _run("--resume", job, "--journal", str(path), "--samplers", "1", "--json")
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(proc.stdout)
    assert result["accepted"] == first["accepted"]
    assert result["journal"]["resumed_tickets"] == 1200


JOURNALED = "differs from job JOB's journaled setting"


@pytest.mark.parametrize(
    ("flags", "expected"),
    [
        (["--seed", "7"], f"--seed 7 {JOURNALED} (seed = 0)"),
        (["--nsam", "100"], f"--nsam 100 {JOURNALED} (abc.n_sam = 200)"),
        (
            ["--no-early-rejection"],
            f"--no-early-rejection {JOURNALED} (abc.early_rejection = True)",
        ),
    ],
)
def test_resume_refuses_job_flags_that_differ_from_the_journaled_ones(
    interrupted, tmp_path, flags, expected
):
    base, job, _ = interrupted
    path = tmp_path / "journal.sqlite"
    shutil.copy(base, path)
    proc = _run("--resume", job, "--journal", str(path), "--samplers", "1", *flags)
    assert proc.returncode == 2, proc.stderr[-2000:]
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith(f"abcrl run: {expected.replace('JOB', job)}; ")


def test_resume_takes_flags_equal_to_the_journaled_ones_and_checks_finished_jobs_too(
    interrupted, tmp_path
):
    base, job, first = interrupted
    path = tmp_path / "journal.sqlite"
    shutil.copy(base, path)
    same = ["--seed", "0", "--nsam", "200", "--epsilon", "0.001", "--json"]
    proc = _run("--resume", job, "--journal", str(path), "--samplers", "1", *same)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads(proc.stdout)["accepted"] == first["accepted"]
    finished = _run("--resume", job, "--journal", str(path), "--seed", "7")
    assert finished.returncode == 2
    assert f"--seed 7 {JOURNALED.replace('JOB', job)}" in finished.stderr


# -- one coordinator per job -------------------------------------------------------------------


def _lock_row(path: Path, job: str, pid: int, started: str) -> None:
    db = sqlite3.connect(path)
    with db:
        db.execute(
            "INSERT OR REPLACE INTO locks VALUES (?, ?, ?, ?, 0)",
            (job, pid, socket.gethostname(), started),
        )
    db.close()


def test_a_job_lock_of_a_live_process_refuses_and_a_dead_ones_is_taken_over(tmp_path):
    """Only a process that is gone (or a pid now reused by another) loses its lock."""
    from abcrl.files.journal import JobLocked, _process_start

    path = tmp_path / "j.sqlite"
    with Journal(path) as journal:
        journal.start("j", b"spec", {"env": "toy"}, n_params=1)
    live = subprocess.Popen(["sleep", "60"])
    try:
        with Journal(path) as journal:
            _lock_row(path, "j", live.pid, _process_start(live.pid))
            with pytest.raises(JobLocked, match=rf"pid {live.pid} on "):
                journal.lock("j")
            _lock_row(path, "j", live.pid, "12345")  # the same pid, another process's start
            journal.lock("j")
    finally:
        live.kill()
        live.wait()
    with Journal(path) as journal:
        _lock_row(path, "j", live.pid, _process_start(os.getpid()))  # gone since
        journal.lock("j")
        journal.lock("j")  # its own lock again: fine
        with Journal(path) as other, pytest.raises(JobLocked):
            _lock_row(path, "j", os.getppid(), _process_start(os.getppid()))
            other.lock("j")
    db = sqlite3.connect(path)
    assert db.execute("SELECT pid FROM locks").fetchall() == [(os.getppid(),)]  # not ours: kept
    db.close()


def test_a_second_coordinator_of_a_running_job_on_one_cluster_refuses_with_one_line(tmp_path):
    """Two coordinators of one job would both answer its leases; the second must not start.

    The first waits for a sampler meanwhile, so it is surely still running. A
    second one with the same journal is stopped by the journal's lock; one with
    a copy of the journal (no lock in it) by the job's liveliness token.
    """
    journal, copy = tmp_path / "journal.sqlite", tmp_path / "copy.sqlite"
    cluster = Cluster(tmp_path)
    try:
        cluster.planner("p")
        first = cluster.run([*LONG_JOB, "--journal", str(journal), "--timeout", "300"], "run-1")
        job = first.job_id()
        second = cluster.run(["--resume", job, "--journal", str(journal)], "run-2")
        assert second.finish(timeout=60) == 2
        said = [x for x in second.lines if x.startswith("abcrl run:")]
        assert len(said) == 1, second.lines
        assert said[0].startswith(
            f"abcrl run: job {job} is being run by another coordinator (pid {first.p.pid} on "
        )

        src, dst = sqlite3.connect(journal), sqlite3.connect(copy)
        src.backup(dst)
        with dst:
            dst.execute("DELETE FROM locks")
        src.close(), dst.close()
        third = cluster.run(["--resume", job, "--journal", str(copy)], "run-3")
        assert third.finish(timeout=60) == 2
        said = [x for x in third.lines if x.startswith("abcrl run:")]
        assert len(said) == 1, third.lines
        assert said[0].startswith(
            f"abcrl run: job {job} is being run by another coordinator on this cluster (its "
            f"token abcrl/v1/alive/job/{job} is up)"
        )

        cluster.sampler("s-a")
        assert first.json()["job"] == job  # undisturbed
        db = sqlite3.connect(journal)
        assert db.execute("SELECT COUNT(*) FROM locks").fetchone() == (0,)  # released at finish
        db.close()
    finally:
        cluster.stop()


# -- a full disk -------------------------------------------------------------------------------


def test_a_full_disk_pauses_journaling_and_the_job_still_finishes_and_resumes(small_disk):
    """The job's answer reaches stdout with one warning; the journaled part resumes later."""
    path = small_disk / "journal.sqlite"
    Journal(path).close()  # the empty journal fits; ~1400 tickets' worth will not
    filler = fill(small_disk, leave=96 * 1024)
    proc = _run("--samplers", "1", "--json", "--journal", str(path), *SHORT_JOB)
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(proc.stdout)
    assert "Traceback" not in proc.stderr
    paused = [x for x in proc.stderr.splitlines() if "journaling paused" in x]
    assert len(paused) == 1 and "database or disk is full" in paused[0], proc.stderr

    filler.unlink()
    with Journal(path) as journal:  # every row that made it in is whole and checks out
        kept = journal.load(result["job"])
    assert not kept.finished and 0 < len(kept.results) < result["tickets_simulated"]
    again = _run("--resume", result["job"], "--journal", str(path), "--samplers", "1", "--json")
    assert again.returncode == 0, again.stderr[-2000:]
    resumed = json.loads(again.stdout)
    assert resumed["accepted"] == result["accepted"]
    assert resumed["journal"]["resumed_tickets"] == len(kept.results)


def test_a_journal_of_the_previous_schema_is_upgraded_in_place_and_still_loads(tmp_path):
    """Version 0 (no checksums, no locks): its rows load unchecked, new rows get checksums."""
    path = tmp_path / "old.sqlite"
    db = sqlite3.connect(path)
    db.executescript(
        "CREATE TABLE jobs (id TEXT PRIMARY KEY, created REAL NOT NULL, spec BLOB NOT NULL, "
        "run TEXT NOT NULL, n_params INTEGER NOT NULL, finished REAL, result TEXT);"
        "CREATE TABLE tickets (job TEXT NOT NULL REFERENCES jobs(id), k INTEGER NOT NULL, "
        "theta BLOB NOT NULL, utility REAL NOT NULL, distance REAL NOT NULL, "
        "complete INTEGER NOT NULL, PRIMARY KEY (job, k)) WITHOUT ROWID;"
    )
    with db:
        db.execute("INSERT INTO jobs VALUES ('j', 0, x'00', '{\"env\": \"toy\"}', 1, NULL, NULL)")
        db.execute("INSERT INTO tickets VALUES ('j', 0, ?, 1.0, 2.0, 1)", (b"\0" * 8,))
    db.close()
    with Journal(path) as journal:
        journal.add("j", TicketResults(np.array([1]), np.ones((1, 1)), np.ones(1), np.ones(1)))
        got = journal.load("j").results
    np.testing.assert_array_equal(got.distance, [2.0, 1.0])
    db = sqlite3.connect(path)
    assert db.execute("PRAGMA user_version").fetchone() == (1,)
    assert [c is None for (c,) in db.execute("SELECT checksum FROM tickets ORDER BY k")] == [
        True,
        False,
    ]
    db.close()


def test_abcrl_jobs_lists_the_journals_jobs_and_how_to_resume_the_interrupted(tmp_path):
    import json as json_
    import subprocess
    import sys

    from abcrl import envs
    from abcrl.code_id import code_id
    from abcrl.files.journal import Journal
    from abcrl.net.jobspec import job_to_wire
    from abcrl.net.messages import encode
    from abcrl.sequential import SolveSettings, ticket_job

    job = ticket_job(envs.make("pendulum"), 50.0, SolveSettings(n_dat=5, statistic="utility"))
    ours = encode("job_spec", job_to_wire("loop-abc-r2", job))
    theirs = encode("job_spec", {**job_to_wire("job-old", job), "code": "0123456789abcdef"})
    path = tmp_path / "journal.sqlite"
    with Journal(path) as journal:
        journal.start("job-old", theirs, {"env": "pendulum"}, 5)  # another abcrl's
        journal.unlock("job-old")
        journal.start("job-done", b"spec", {"env": "pendulum", "settings": {"engine": "fast"}}, 6)
        journal.finish("job-done", {"accepted": {"ticket": 3}, "epsilon": 0.02,
                                    "values": {"abc_lspi": 99.5}})  # fmt: skip
        journal.start("loop-abc-r2", ours, {"env": "mountain-car"}, 7)
        journal.unlock("loop-abc-r2")  # its coordinator is gone: interrupted
        journal.start("job-edited", b"spec", {"env": "pendulum"}, 5)  # a hand-edited result
        journal.finish("job-edited", {"accepted": {"ticket": [1, 2]}, "epsilon": "x"})
    jobs = [sys.executable, "-m", "abcrl", "jobs", "--journal", str(path)]
    out = subprocess.run(jobs, capture_output=True, text=True, timeout=60, check=True).stdout
    lines = out.splitlines()
    assert lines[0] == f"{path}: 4 job(s), newest first"
    old = [line for line in lines if "job-old" in line]  # not offered for --resume
    assert old[0].endswith(f"interrupted, 0 tickets journaled by abcrl code 0123456789abcdef "
                           f"(this is {code_id()}): it cannot be resumed"), lines  # fmt: skip
    lines = [line for line in lines if "job-old" not in line]
    edited = [line for line in lines if "job-edited" in line]
    assert edited[0].endswith("finished (its result in the journal is unreadable)"), lines
    lines = [line for line in lines if "job-edited" not in line]
    assert "loop-abc-r2" in lines[1] and lines[1].endswith(
        f"interrupted, 0 tickets journaled: abcrl online --resume loop-abc --journal {path}"
    )
    assert "job-done" in lines[2] and lines[2].endswith(
        "finished: ticket 3 at ε=0.02, its policy's value 99.500"
    )
    assert lines[2].split()[2] == "fast" and lines[1].split()[2] == "?"  # no settings kept
    listed = json_.loads(subprocess.run([*jobs, "--json"], capture_output=True, text=True,
                                        timeout=60, check=True).stdout)  # fmt: skip
    listed = [j for j in listed if j["id"] not in ("job-edited", "job-old")]
    assert [(j["id"], j["state"], j["env"], j["engine"]) for j in listed] == [
        ("loop-abc-r2", "interrupted", "mountain-car", None),
        ("job-done", "finished", "pendulum", "fast"),
    ]
    assert listed[0]["resume"] == f"abcrl online --resume loop-abc --journal {path}"
    missing = subprocess.run([*jobs[:-1], str(tmp_path / "none.sqlite")], capture_output=True,
                             text=True, timeout=60)  # fmt: skip
    assert missing.returncode == 2 and missing.stderr.startswith("abcrl jobs: no journal at ")


def test_abcrl_jobs_refuses_a_file_that_is_not_a_journal_and_leaves_it_as_it_was(tmp_path):
    """A listing must not turn someone's SQLite file (or an empty one) into a journal."""
    import sqlite3
    import subprocess
    import sys

    other, empty = tmp_path / "other.sqlite", tmp_path / "empty.sqlite"
    with sqlite3.connect(other) as db:
        db.execute("CREATE TABLE t (a)")
    empty.write_bytes(b"")
    for path in (other, empty):
        before = path.read_bytes()
        proc = subprocess.run([sys.executable, "-m", "abcrl", "jobs", "--journal", str(path)],
                              capture_output=True, text=True, timeout=60)  # fmt: skip
        assert proc.returncode == 2
        assert proc.stderr.strip() == f"abcrl jobs: {str(path)!r} is not an abcrl journal (no " \
            "jobs and tickets tables)"
        assert path.read_bytes() == before
        assert sorted(p.name for p in tmp_path.iterdir()) == ["empty.sqlite", "other.sqlite"]


def test_online_resume_of_a_rounds_id_points_at_its_loop(tmp_path):
    import subprocess
    import sys

    from abcrl.files.journal import Journal

    path = tmp_path / "journal.sqlite"
    with Journal(path) as journal:
        journal.start("loop-abc-r1", b"spec", {"env": "pendulum"}, 6)
        journal.unlock("loop-abc-r1")
        journal.start("job-123", b"spec", {"env": "pendulum"}, 6)
        journal.unlock("job-123")
    for given, says in [
        ("loop-abc-r1", f"that is a round of the loop loop-abc; resume the loop: abcrl online "
                        f"--resume loop-abc --journal {path}"),
        ("loop-abc-r1-g2", "that is not a round of the loop loop-abc"),  # none journaled
        ("loop-abc-r3", "that is not a round of the loop loop-abc; resume the loop"),
        ("job-123", f"that is a job, not a loop; resume it with abcrl run --resume job-123 "
                    f"--journal {path}"),
        ("loop-zzz", f"no loop of that id in {path}"),
    ]:  # fmt: skip
        proc = subprocess.run(
            [sys.executable, "-m", "abcrl", "online", "--resume", given, "--journal", str(path)],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1, proc.stderr
        assert lines[0].startswith(f"abcrl online: --resume {given}: {says}"), lines


def test_a_journaled_simulator_that_cannot_be_made_here_is_a_usage_error_naming_it():
    """Its module off this PYTHONPATH was called an unusable journal record."""
    from abcrl.cli.jobs import UsageError, journaled_simulator

    record = {"env": "abcrl_no_such_module:Sim"}
    said = r"loop loop-x: its simulator cannot be made here: cannot load simulator 'abcrl_no"
    with pytest.raises(UsageError, match=said):
        journaled_simulator("loop loop-x", record)


def test_abcrl_jobs_says_an_smc_generation_is_one_not_a_ticket_it_accepted():
    """It said 'finished: ticket 0 at ε=1.556' of a generation, which plans nothing."""
    from abcrl.cli.journal import _state

    row = {"id": "job-abc-g2", "state": "finished", "result": {"ticket": 0, "epsilon": 1.5561}}
    assert _state(row) == "finished: generation 2 of job-abc at ε=1.556"
    row = {"id": "job-abc", "state": "finished",
           "result": {"ticket": 7, "epsilon": 0.5, "abc_lspi": -40.0}}  # fmt: skip
    assert _state(row) == "finished: ticket 7 at ε=0.5, its policy's value -40.000"
