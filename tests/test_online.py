"""The online loop: rounds of ABC, planning, acting and appending, in process and on a cluster.

The cluster tests use real processes on loopback: the loop gives the rounds of
the in-process loop for one or two samplers, and after a SIGKILL of the
coordinator mid-loop ``--resume`` finishes it with the same rounds.
"""

from __future__ import annotations

import contextlib
import json
import re
import signal
import sqlite3
import subprocess
import time
from dataclasses import replace

import numpy as np
import pytest
from cluster import ABCRL, Cluster, free_port

from abcrl import envs
from abcrl.online_loop import OnlineLoop, OnlineSettings, round_seed
from abcrl.rejection import AbcSettings
from abcrl.sequential import SolveSettings

# The loop as docs/online.md runs it: ends over several policies (the whole log's block
# travels in the job spec) and the nearest rule (decided by the coordinator's ledger).
LOOP = ["--env", "mountain-car", "--ndat", "5", "--rounds", "3", "--episodes", "5"]
LOOP += ["--statistic", "ends", "--nearest", "--accept", "5", "--nsam", "100"]
LOOP += ["--nrol", "200", "--eval-episodes", "20", "--ntrj", "20"]
SETTINGS = SolveSettings(
    n_dat=5, statistic="ends", abc=AbcSettings(n_sam=100, accept=5, nearest=True), n_rol=200,
    eval_episodes=20, n_trj=20,
)  # fmt: skip
ONLINE = OnlineSettings(rounds=3, episodes=5)
#: What two runs of one loop must agree on, round by round (not timings or workers).
SAME = ("round", "episodes", "seed", "accepted", "posterior", "epsilon", "value", "lspi",
        "realised", "deployed", "judged", "planned", "feature_stride")  # fmt: skip


@pytest.fixture(scope="module")
def reference() -> dict:
    return OnlineLoop(envs.make("mountain-car"), SETTINGS, ONLINE).run()


def same_rounds(a: dict, b: dict) -> None:
    assert len(a["rounds"]) == len(b["rounds"]) == ONLINE.rounds
    for x, y in zip(a["rounds"], b["rounds"], strict=True):
        assert {k: x[k] for k in SAME} == {k: y[k] for k in SAME}, x["round"]
    assert a["policy"] == b["policy"]


def test_each_round_learns_from_every_episode_so_far_under_its_own_policy(reference):
    rounds = reference["rounds"]
    assert [r["episodes"] for r in rounds] == [5, 10, 15]
    # each round's log chooses ψ's stride: 5 episodes are too few to measure its noise
    assert rounds[0]["feature_stride"] == 1 and all("feature_stride" in r for r in rounds)
    assert len({r["seed"] for r in rounds}) == 3
    assert rounds[0]["seed"] == round_seed(SETTINGS.seed, 1)
    loop = OnlineLoop(envs.make("mountain-car"), SETTINGS, ONLINE)
    first = loop.step()
    assert first == {**rounds[0], "seconds": first["seconds"], "timing": first["timing"]}
    # the log now holds the random start and the round's own policy, 5 episodes each
    assert loop.data.utility.size == 10 and len(loop.data.policies) == 2
    assert np.bincount(loop.data.policy).tolist() == [5, 5]
    post = rounds[-1]["posterior"]
    assert len(post["mean"]) == len(post["sd"]) == 7


def test_a_round_deploys_the_better_policy_in_the_accepted_model(reference):
    previous = None
    for r in reference["rounds"]:
        judged = r["judged"]
        # the last round's deployed policy is a candidate from round 2 on
        assert set(judged) == {"abc_lspi", "lspi"} | ({"previous"} if previous else set())
        best = max(judged, key=lambda k: (judged[k], k == "abc_lspi"))  # ties: planned
        assert r["deployed"] == best
        values = {"abc_lspi": r["planned"], "lspi": r["lspi"], "previous": previous}
        assert r["value"] == values[best]
        previous = r["value"]
    planned = OnlineLoop(envs.make("mountain-car"), SETTINGS, replace(ONLINE, deploy="planned"))
    first = planned.step()
    assert first["deployed"] == "abc_lspi" and first["judged"] == {}
    assert first["value"] == first["planned"] == reference["rounds"][0]["planned"]
    with pytest.raises(ValueError, match="deploy"):
        OnlineSettings(rounds=1, episodes=1, deploy="oracle")


def test_bad_loop_settings_are_one_line_and_exit_2(tmp_path):
    for args, text in (
        (["--env", "mountain-car", "--ndat", "5", "--episodes", "5"], "required: --rounds ("),
        ([*LOOP, "--explore", "2"], "--explore"),
        ([*LOOP, "--deploy", "oracle"], "--deploy: invalid choice: 'oracle'"),
        ([*LOOP, "--resume", "loop-0"], "--resume LOOP_ID takes the loop's own settings"),
        (["--resume", "loop-0", "--ndat", "5"], "--resume LOOP_ID takes the loop's own settings"),
        ([*LOOP, "--ntrj", "2"], "raise --ntrj to at least 3"),  # a policy per round
        (["--env", "mountain-car", "--ndat", "5", "--rounds", "2"], "required: --episodes"),
    ):
        proc = subprocess.run([*ABCRL, "online", *args, "--no-journal"], capture_output=True,
                              text=True, timeout=60, cwd=tmp_path)  # fmt: skip
        assert proc.returncode == 2, proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1 and text in proc.stderr, proc.stderr


def test_a_journal_that_is_a_folder_is_one_line_and_exit_2(tmp_path):
    for extra in ([*LOOP], ["--resume", "loop-000000000000"]):
        proc = subprocess.run([*ABCRL, "online", *extra, "--journal", str(tmp_path)],
                              capture_output=True, text=True, timeout=60)  # fmt: skip
        assert proc.returncode == 2 and "is a directory, not a journal file" in proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_a_loop_that_never_journaled_a_round_does_not_offer_a_resume(tmp_path):
    dead = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.run(
        [*ABCRL, "online", *LOOP, "--connect", dead, "--timeout", "2", "--journal",
         str(tmp_path / "j.sqlite")], capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 1, proc.stderr
    assert "--resume" not in proc.stderr and "Traceback" not in proc.stderr


def test_an_out_folder_that_cannot_be_written_exits_1_with_the_result_on_stdout(tmp_path):
    proc = subprocess.run(
        [*ABCRL, "online", *LOOP[:5], "1", *LOOP[6:], "--no-journal", "--json", "--samplers",
         "1", "--out", "/proc/abcrl-cannot-write"], capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 1, proc.stderr
    assert "cannot write --out /proc/abcrl-cannot-write" in proc.stderr
    assert len(json.loads(proc.stdout)["rounds"]) == 1


def test_online_on_one_or_two_samplers_gives_the_rounds_of_the_loop_in_process(
    tmp_path, reference
):
    c = Cluster(tmp_path)
    try:
        c.sampler("s-1")
        c.planner("p-1")
        one = c._start(["online", "--connect", c.endpoint, "--json", *LOOP, "--no-journal"], "o1")
        same_rounds(reference, one.json(timeout=300))
        c.sampler("s-2")
        two = c._start(["online", "--connect", c.endpoint, "--json", *LOOP, "--no-journal",
                        "--out", str(tmp_path / "out")], "o2")  # fmt: skip
        out = two.json(timeout=300)
    finally:
        c.stop()
    same_rounds(reference, out)
    assert set(out["workers"]) == {"s-1", "s-2"}
    written = json.loads((tmp_path / "out" / "online.json").read_text())
    same_rounds(reference, written)
    assert "Warning" not in "".join(two.lines)  # online.png with one-point posteriors
    assert {p.name for p in (tmp_path / "out").iterdir()} >= {
        "online.json", "history.npz", "policy.npz", "online.png",
    }  # fmt: skip
    (tmp_path / "out" / "online.png").unlink()
    report = subprocess.run([*ABCRL, "report", str(tmp_path / "out")], capture_output=True,
                            text=True, timeout=120)  # fmt: skip
    assert report.returncode == 0, report.stderr
    table = report.stdout.splitlines()
    assert table[0].endswith("online loop of mountain-car, seed 0, 3 of 3 rounds of 5 episodes "
                             "(deploy best, explore 0.0)")  # fmt: skip
    for r, row in zip(written["rounds"], table[2:5], strict=True):
        assert row.split()[:2] == [str(r["round"]), str(r["episodes"])]
        assert row.split()[3] == f"{r['value']:.2f}"
    assert (tmp_path / "out" / "online.png").is_file()  # drawn again


def test_a_loop_killed_mid_round_resumes_to_the_same_rounds(tmp_path, reference):
    journal = str(tmp_path / "journal.sqlite")
    c = Cluster(tmp_path)
    try:
        c.sampler("s-1")
        c.sampler("s-2")
        c.planner("p-1")
        first = c._start(["online", "--connect", c.endpoint, "--json", "--verbose", *LOOP,
                          "--journal", journal], "online-1")  # fmt: skip
        line = first.wait_for_line("journaled in", timeout=60)
        loop_id = re.search(r"loop (loop-[0-9a-f]+) journaled", line).group(1)
        first.wait_for_line("round 1/3", timeout=180)
        journaled = _wait_for_tickets(journal, f"{loop_id}-r2")  # round 2 is under way
        first.signal(signal.SIGKILL)
        assert first.finish(timeout=30) == -signal.SIGKILL
        # A round is not a run of its own: abcrl run --resume says which command resumes it.
        round_2 = c._start(["run", "--resume", f"{loop_id}-r2", "--journal", journal], "run-r2")
        assert round_2.finish(timeout=60) == 2
        said = f"resume the loop, abcrl online --resume {loop_id} --journal {journal}"
        assert f"online loop {loop_id}: {said}" in round_2.lines[-1], round_2.lines
        resume = ["online", "--connect", c.endpoint, "--resume", loop_id, "--journal", journal]
        same = ["--nsam", "100", "--rounds", "3"]  # equal to the journal's: accepted
        again = c._start([*resume, "--json", *same], "online-2")
        out = again.json(timeout=300)
        for flag, text in (
            (["--nsam", "200"], "--nsam 200 differs from loop"),
            (["--rounds", "4"], "--rounds 4 differs from loop"),
        ):
            other = c._start([*resume, *flag], f"online{flag[0]}")
            assert other.finish(timeout=60) == 2
            assert text in other.lines[-1] and "drop the flag" in other.lines[-1], other.lines
    finally:
        c.stop()
    same_rounds(reference, out)
    assert out["loop"] == loop_id
    assert journaled > 0
    assert "resumed: 0 journaled tickets" not in "".join(again.lines)


def _wait_for_tickets(journal: str, job_id: str, timeout: float = 120.0) -> int:
    """Tickets of ``job_id`` in the journal, once there are some and the job is unfinished."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with contextlib.suppress(sqlite3.Error), sqlite3.connect(journal, timeout=1) as db:
            (n,) = db.execute("SELECT COUNT(*) FROM tickets WHERE job = ?", (job_id,)).fetchone()
            row = db.execute("SELECT finished FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if n and row is not None and row[0] is None:
                return n
        time.sleep(0.005)
    raise TimeoutError(f"no tickets of {job_id} journaled within {timeout} s")
