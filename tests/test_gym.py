"""A gymnasium classic-control environment as the simulator class, end to end."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

pytest.importorskip("gymnasium")

from cluster import ABCRL, Cluster, same_answer

JOB = Path(__file__).with_name("data") / "cartpole.toml"


def abcrl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*ABCRL, *args], capture_output=True, text=True, timeout=600)


def test_cartpole_runs_on_two_samplers_as_in_solve_and_plans_better_than_random():
    solved = abcrl("solve", str(JOB), "--json")
    assert solved.returncode == 0, solved.stderr
    ran = abcrl("run", str(JOB), "--samplers", "2", "--json", "--no-journal")
    assert ran.returncode == 0, ran.stderr
    a, b = json.loads(solved.stdout), json.loads(ran.stdout)
    same_answer(a, b)
    assert a["env"] == "gymnasium:CartPole-v1"
    assert 0.25 <= a["accepted"]["theta"][0] <= 0.75  # length, from the default prior
    assert a["values"]["abc_lspi"] > a["values"]["random"] + 20
    assert sum(w["tickets"] for w in b["workers"].values()) == b["tickets_simulated"]


def test_a_worker_without_allow_gymnasium_refuses_a_gymnasium_job(tmp_path):
    c = Cluster(tmp_path)
    try:
        c.sampler("s-1")  # built-ins only
        c.planner("p-1")
        run = c.run([str(JOB), "--no-journal", "--timeout", "20"])
        assert run.finish(timeout=120) == 1
        assert "start the worker with --allow gymnasium" in run.lines[-1]
    finally:
        c.stop()


def test_a_gymnasium_simulator_needs_its_parameters():
    proc = abcrl("solve", "--env", "gymnasium:CartPole-v1", "--ndat", "5")
    assert proc.returncode == 2
    assert "a gymnasium simulator needs its θ attributes" in proc.stderr
