import csv
import json
import math
import subprocess
import sys

import numpy as np

from abcrl.experiments.offline import bootstrap_ci, run_seed, summarise

SMOKE = [
    "experiment",
    "offline",
    "--env",
    "pendulum",
    "--ndat",
    "2,20",
    "--runs",
    "2",
    "--statistic",
    "hoeffding,utility",
    "--workers",
    "2",
    "--nsam",
    "100",
    "--nrol",
    "200",
    "--eval-episodes",
    "50",
]


def abcrl(*args):
    return subprocess.run(
        [sys.executable, "-m", "abcrl", *args],
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )


def read_rows(path):
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def test_offline_smoke_writes_every_file_and_resumes(tmp_path):
    out = tmp_path / "exp"
    abcrl(*SMOKE, "--out", str(out))
    rows = read_rows(out / "runs.csv")
    assert len(rows) == 2 * 2 * 2
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary) == 2 * 2 * 3  # statistics × N_dat × methods
    for r in summary:
        assert set(r) >= {
            "env",
            "statistic",
            "n_dat",
            "method",
            "mean",
            "ci_low",
            "ci_high",
            "runs",
            "seconds_mean",
        }
        assert r["method"] in ("abc_lspi", "lspi", "random") and r["runs"] == 2
        for k in ("mean", "ci_low", "ci_high", "seconds_mean"):
            assert math.isfinite(r[k])
        assert r["ci_low"] <= r["mean"] <= r["ci_high"]
    png = out / "fig3-pendulum.png"
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"

    # Resume: nothing is redone; a lost row is redone and comes back identical.
    lost = rows[3]
    with (out / "runs.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(r for r in rows if r is not lost)
    abcrl(*SMOKE, "--out", str(out), "--no-plot")
    again = read_rows(out / "runs.csv")
    assert len(again) == len(rows)
    redone = again[-1]
    drop = ("seconds_abc_lspi", "seconds_lspi", "seconds_total")
    assert {k: v for k, v in redone.items() if k not in drop} == {
        k: v for k, v in lost.items() if k not in drop
    }


def test_run_seeds_depend_on_their_coordinates_only():
    assert run_seed(0, 10, 3) == run_seed(0, 10, 3)
    seeds = {run_seed(s, n, r) for s in range(3) for n in (1, 10, 100) for r in range(20)}
    assert len(seeds) == 3 * 3 * 20 and all(0 <= x < 2**63 for x in seeds)


def test_bootstrap_interval_covers_the_mean_at_the_right_width():
    x = np.random.default_rng(0).normal(10.0, 2.0, 400)
    lo, hi = bootstrap_ci(x)
    se = x.std(ddof=1) / math.sqrt(x.size)
    assert lo < x.mean() < hi
    assert abs((hi - lo) - 2 * 1.96 * se) < 0.25 * (2 * 1.96 * se)


def test_summary_groups_by_statistic_and_n_dat():
    rows = [
        {
            "env": "pendulum",
            "statistic": "utility",
            "n_dat": n,
            "abc_lspi": v,
            "lspi": 1.0,
            "random": 0.5,
            "seconds_abc_lspi": 2.0,
            "seconds_lspi": 0.1,
        }
        for n, v in ((10, 50.0), (10, 70.0), (100, 97.0))
    ]
    s = {(r["n_dat"], r["method"]): r for r in summarise(rows)}
    assert s[(10, "abc_lspi")]["mean"] == 60.0 and s[(10, "abc_lspi")]["runs"] == 2
    assert s[(100, "abc_lspi")]["paper"] == 97.3
    assert s[(10, "lspi")]["seconds_mean"] == 0.1


def test_value_distribution_smoke(tmp_path):
    out = tmp_path / "fig2"
    abcrl(
        "experiment",
        "value-distribution",
        "--ndat",
        "50",
        "--nsam",
        "300",
        "--true-episodes",
        "200",
        "--out",
        str(out),
    )
    summary = json.loads((out / "fig2-summary.json").read_text())
    eps1, eps01 = summary["levels"]
    assert eps1["epsilon"] == 1.0 and eps01["epsilon"] == 0.1
    assert 0 < eps01["accepted"] <= eps1["accepted"] < 300  # a tighter ε accepts fewer
    rows = read_rows(out / "fig2.csv")
    assert len(rows) == eps1["accepted"] + eps01["accepted"]
    assert all(
        abs(float(r["value_run"]) - summary["data_utility"]) < float(r["epsilon"]) for r in rows
    )
    assert (out / "fig2-value-distribution.png").read_bytes()[:4] == b"\x89PNG"


def test_offline_on_a_local_cluster_gives_the_same_rows(tmp_path):
    base = [
        "experiment",
        "offline",
        "--env",
        "mountain-car",
        "--ndat",
        "3,30",
        "--runs",
        "2",
        "--statistic",
        "utility",
        "--workers",
        "2",
        "--nsam",
        "100",
        "--nrol",
        "200",
        "--eval-episodes",
        "30",
        "--no-plot",
    ]
    abcrl(*base, "--out", str(tmp_path / "local"))
    abcrl(*base, "--samplers", "2", "--out", str(tmp_path / "cluster"))
    drop = {"seconds_abc_lspi", "seconds_lspi", "seconds_total", "tickets_simulated"}

    def rows(name):
        got = read_rows(tmp_path / name / "runs.csv")
        return sorted(
            ({k: v for k, v in r.items() if k not in drop} for r in got),
            key=lambda r: (int(r["n_dat"]), int(r["run"])),
        )

    assert len(rows("cluster")) == 4
    assert rows("local") == rows("cluster")


def test_ctrl_c_stops_an_offline_experiment_in_one_line_even_in_the_background(tmp_path):
    """Started with SIGINT ignored (a shell's background job), it ran to its end; with
    Ctrl-C reaching the whole process group, its starting workers printed tracebacks."""
    import os
    import signal
    import time

    def background() -> None:
        os.setpgrp()
        signal.signal(signal.SIGINT, signal.SIG_IGN)

    args = ["experiment", "offline", "--env", "mountain-car", "--ndat", "5,10,20", "--runs",
            "6", "--nsam", "200", "--ntrj", "20", "--nrol", "300", "--eval-episodes", "50",
            "--statistic", "utility", "--no-plot", "--epsilon", "0.1", "--workers", "2",
            "--out", str(tmp_path / "exp")]  # fmt: skip
    proc = subprocess.Popen(
        [sys.executable, "-m", "abcrl", *args],
        stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, preexec_fn=background,
    )  # fmt: skip
    runs = tmp_path / "exp" / "runs.csv"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if runs.exists() and len(runs.read_text().splitlines()) >= 2:  # a run is in
            break
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "abcrl experiment: interrupted" in err, err
    assert len(runs.read_text().splitlines()) < 1 + 18  # it did not run on to the end
