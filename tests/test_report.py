"""--out DIR and abcrl report DIR: what a job leaves on disk, and its pictures."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from cluster import fill

ABCRL = [sys.executable, "-m", "abcrl"]
JOB = ["--env", "pendulum", "--ndat", "30", "--statistic", "utility", "--accept", "20"]
JOB += ["--epsilon", "0.2", "--nrol", "300", "--eval-episodes", "50"]


def abcrl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*ABCRL, *args], capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("command", ["solve", "run"])
def test_out_writes_the_result_the_tickets_the_posterior_and_the_policy(tmp_path, command):
    out = tmp_path / "job"
    extra = ["--no-journal"] if command == "run" else []
    proc = abcrl(command, *JOB, "--json", "--out", str(out), *extra)
    assert proc.returncode == 0, proc.stderr
    printed = json.loads(proc.stdout)
    on_disk = json.loads((out / "result.json").read_text())
    assert on_disk["accepted"] == printed["accepted"]
    with np.load(out / "posterior.npz") as post, np.load(out / "tickets.npz") as t:
        assert post["ticket"].tolist() == printed["posterior"]["ticket"]
        assert post["ticket"][0] == printed["accepted"]["ticket"]
        assert np.all(post["distance"] < post["epsilon"])
        assert set(post["ticket"].tolist()) <= set(t["ticket"].tolist())
        # every ticket of the rounds tried; run's samplers may have run ahead of the decision
        tried = printed["rounds"] * printed["settings"]["abc"]["n_sam"]
        assert t["ticket"].max() < tried
        if command == "solve":
            assert t["ticket"].size == printed["tickets_simulated"]
        else:
            assert t["ticket"].size <= printed["tickets_simulated"]
        # every ticket below the decision is known and was rejected, except those kept
        below = t["ticket"] < post["ticket"][-1]
        hits = t["ticket"][below & (t["distance"] < t["epsilon"])]
        assert hits.tolist() == post["ticket"][:-1].tolist()
        tickets = t["ticket"].tolist()
    from abcrl.files.journal import Journal

    with Journal(out / "journal.sqlite") as journal:
        (job,) = journal.jobs()
        kept = journal.load(job["id"])
    assert kept.finished and kept.result["accepted"] == printed["accepted"]
    assert kept.results.ticket.tolist() == tickets


def test_report_prints_a_summary_and_draws_the_pictures(tmp_path):
    out = tmp_path / "job"
    assert abcrl("solve", *JOB, "--out", str(out)).returncode == 0
    proc = abcrl("report", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "posterior sample: 20 accepted θ" in proc.stdout
    assert "θ* 9.8" in proc.stdout  # g, beside its posterior mean and sd
    for name in ("posterior-marginals", "posterior-pairs", "rounds", "distances", "policy"):
        png = out / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name

    swapped = abcrl("report", str(out), "--axes", "phi_dot,phi")  # the policy map's axes
    assert swapped.returncode == 0, swapped.stderr
    bad = abcrl("report", str(out), "--axes", "phi,omega")
    assert bad.returncode == 2
    assert "--axes 'phi,omega': give two different state variables of phi, phi_dot" in bad.stderr

    # a hand-edited result.json: one line, not report's traceback
    result = json.loads((out / "result.json").read_text())
    (out / "result.json").write_text(json.dumps({**result, "values": None}))
    edited = abcrl("report", str(out), "--no-plots")
    assert edited.returncode == 2 and edited.stderr.count("\n") == 1, edited.stderr
    assert "its files are not as abcrl wrote them (edited?)" in edited.stderr
    (out / "result.json").write_text(json.dumps(result))

    # `abcrl report DIR | head -1` where head has already left: no traceback, SIGPIPE's status
    gone, stdout = os.pipe()
    os.close(gone)
    proc = subprocess.run([*ABCRL, "report", str(out)], stdout=stdout, stderr=subprocess.PIPE)
    os.close(stdout)
    assert (proc.returncode, proc.stderr) == (141, b"")


def test_a_posterior_smaller_than_asked_for_is_said_by_solve_and_report(tmp_path):
    out = tmp_path / "job"
    small = [*JOB, "--epsilon", "0.01", "--out", str(out)]  # the last --epsilon wins
    proc = abcrl("solve", *small, "--json")
    assert proc.returncode == 0, proc.stderr
    kept = len(json.loads(proc.stdout)["posterior"]["ticket"])
    assert 1 <= kept < 20
    note = f"note: kept {kept} of --accept 20: the deciding round (ε = 0.01) accepted {kept}"
    assert note in proc.stderr
    assert note in abcrl("report", str(out), "--no-plots").stdout
    full = abcrl("solve", *JOB, "--json")  # ε 0.2: twenty accepted, nothing to say
    assert full.returncode == 0 and "note:" not in full.stderr


def test_under_the_nearest_rule_the_folder_and_report_show_the_one_epsilon_it_set(tmp_path):
    out = tmp_path / "job"
    proc = abcrl("solve", *JOB, "--nsam", "100", "--nearest", "--out", str(out), "--json")
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    with np.load(out / "tickets.npz") as t, np.load(out / "posterior.npz") as p:
        assert t["ticket"].size == 100 and np.all(t["epsilon"] == result["epsilon"])
        assert p["ticket"].size == 20 and np.all(p["distance"] <= result["epsilon"])
        assert np.all(p["epsilon"] == result["epsilon"])
    report = abcrl("report", str(out))
    assert report.returncode == 0, report.stderr
    assert "the first by number of the 20 nearest of 100 draws" in report.stdout
    assert not (out / "rounds.png").exists() and (out / "distances.png").exists()


def test_run_keeps_on_disk_only_the_rounds_abc_tried(tmp_path):
    """Round 0 decides only when all of it is in, and the samplers have leased ahead by then."""
    out = tmp_path / "job"
    whole_round = [*JOB, "--epsilon", "0.01", "--out", str(out), "--no-journal", "--json"]
    proc = abcrl("run", *whole_round)
    assert proc.returncode == 0, proc.stderr
    printed = json.loads(proc.stdout)
    assert printed["rounds"] == 1
    with np.load(out / "tickets.npz") as t:
        assert t["ticket"].tolist() == list(range(1000))  # all of round 0, nothing after
    assert "after 1 round(s), " in abcrl("report", str(out), "--no-plots").stdout


def test_report_of_a_directory_without_a_job_exits_2(tmp_path):
    proc = abcrl("report", str(tmp_path))
    assert proc.returncode == 2
    assert "no result.json; write one with --out" in proc.stderr
    (tmp_path / "online.json").write_text("{}")  # not what abcrl online --out writes
    proc = abcrl("report", str(tmp_path))
    assert proc.returncode == 2 and "online.json: no rounds" in proc.stderr, proc.stderr
    (tmp_path / "online.json").write_text('{"rounds": [{"round": 1}]}')
    proc = abcrl("report", str(tmp_path), "--no-plots")
    assert proc.returncode == 2 and "online.json: no env, episodes, epsilon" in proc.stderr
    assert len(proc.stderr.splitlines()) == 1


@pytest.mark.parametrize("command", ["solve", "run"])
def test_a_full_disk_keeps_the_previous_out_folder_whole_and_the_result_reaches_stdout(
    small_disk, command
):
    """The second run's folder does not fit: DIR keeps the first run, whole; stdout the second."""
    out = small_disk / "out"
    extra = ["--no-journal", "--samplers", "1"] if command == "run" else []
    assert abcrl(command, *JOB, "--out", str(out), *extra).returncode == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    fill(small_disk, leave=16 * 1024)  # run.json fits, the tickets do not
    proc = abcrl(command, *JOB, "--epsilon", "0.3", "--json", "--out", str(out), "--force", *extra)
    assert proc.returncode == 1, proc.stderr
    assert json.loads(proc.stdout)["settings"]["abc"]["epsilon"] == 0.3
    said = [x for x in proc.stderr.splitlines() if not x.startswith("warning: ")]  # diagnostics
    assert said[-1] == (
        f"abcrl {command}: cannot write --out {out}: No space left on device; the previous "
        "run's folder is kept; the result is on stdout only"
    )
    assert "Traceback" not in proc.stderr
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(os.listdir(small_disk)) == ["filler", "out"]  # no temporary folder left


def test_out_replaces_an_earlier_runs_folder_as_a_whole(tmp_path):
    out = tmp_path / "job"
    assert abcrl("solve", *JOB, "--out", str(out)).returncode == 0
    assert abcrl("report", str(out)).returncode == 0  # its pictures belong to the first run
    again = abcrl("solve", *JOB, "--epsilon", "0.3", "--out", str(out))
    assert again.returncode == 2 and again.stderr.strip().splitlines()[-1] == (
        f"abcrl solve: --out {out}: holds an earlier run (distances.png, journal.sqlite, "
        "policy.npz, …); give --force to replace it, or a new folder"
    )
    assert abcrl("solve", *JOB, "--epsilon", "0.3", "--out", str(out), "--force").returncode == 0
    assert json.loads((out / "run.json").read_text())["epsilon0"] == 0.3
    assert json.loads((out / "result.json").read_text())["settings"]["abc"]["epsilon"] == 0.3
    assert not list(out.glob("*.png"))
    assert sorted(os.listdir(tmp_path)) == ["job"]


def test_out_refuses_a_folder_holding_other_files_before_any_work(tmp_path):
    """Replacing DIR whole would delete them: exit 2 with one line, the folder untouched."""
    (tmp_path / "notes.txt").write_text("mine")
    proc = abcrl("solve", *JOB, "--out", str(tmp_path))
    assert proc.returncode == 2
    assert proc.stderr.strip() == (
        f"abcrl solve: --out {tmp_path}: holds files an earlier --out did not write "
        "(notes.txt); the run replaces the whole folder: give a new or empty one"
    )
    assert os.listdir(tmp_path) == ["notes.txt"]


def test_report_without_matplotlib_prints_the_summary_and_says_why_no_figures(tmp_path):
    out = tmp_path / "job"
    assert abcrl("solve", *JOB, "--out", str(out)).returncode == 0
    shadow = tmp_path / "shadow" / "matplotlib"
    shadow.mkdir(parents=True)
    (shadow / "__init__.py").write_text("raise ImportError('not installed')\n")
    env = {**os.environ, "PYTHONPATH": str(shadow.parent)}
    proc = subprocess.run([*ABCRL, "report", str(out)], capture_output=True, text=True, env=env)
    assert proc.returncode == 2
    assert "posterior sample: 20 accepted θ" in proc.stdout  # the text needs no matplotlib
    assert proc.stderr.startswith("abcrl report: no figures: plots need matplotlib: pip install")
    assert proc.stderr.count("\n") == 1 and "--no-plots" in proc.stderr
    text_only = subprocess.run(
        [*ABCRL, "report", str(out), "--no-plots"], capture_output=True, text=True, env=env
    )
    assert text_only.returncode == 0 and "posterior sample: 20 accepted θ" in text_only.stdout


def test_report_on_an_experiments_folder_says_what_it_is(tmp_path):
    """It said 'no result.json; write one with --out' of a folder written with --out."""
    (tmp_path / "experiment.json").write_text("{}")
    out = subprocess.run([*ABCRL, "report", str(tmp_path)], capture_output=True, text=True)
    assert out.returncode == 2
    assert f"{tmp_path}: an experiment's folder (experiment.json): its table is summary.json" in (
        out.stderr
    ), out.stderr


def test_an_smc_runs_out_folder_holds_its_last_generation_at_its_epsilon(tmp_path):
    """tickets.npz and posterior.npz said every ticket was judged at the unused rejection
    ε₀ (0.01), held whatever tickets the sampler had computed (solve 250, run 134 of one
    job), and posterior.npz had no weights."""
    out = tmp_path / "smc"
    job = ["--env", "pendulum", "--ndat", "10", "--seed", "6", "--nrol", "100",
           "--eval-episodes", "10", "--statistic", "utility", "--sampler", "smc",
           "--smc-population", "20", "--smc-generations", "2"]  # fmt: skip
    proc = abcrl("solve", *job, "--out", str(out), "--json")
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    last = result["smc"]["generations"][-1]
    with np.load(out / "tickets.npz") as t, np.load(out / "posterior.npz") as p:
        assert t["ticket"].tolist() == list(range(last["needed"]))
        assert np.all(t["epsilon"] == result["epsilon"]) and np.all(p["epsilon"] == last["epsilon"])
        assert p["weight"].tolist() == result["posterior"]["weight"]
