"""The journal shared by several coordinators: opening races, and rows kept whole."""

from __future__ import annotations

import multiprocessing as mp

import numpy as np

from abcrl.journal import Journal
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
