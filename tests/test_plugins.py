"""A user's simulator: by import path or entry point; workers run only what they allow."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from cluster import ABCRL, Cluster, same_answer

from abcrl import envs

TESTS = Path(__file__).resolve().parent
PLUGIN = "plugins.drift:DriftWalk"
JOB = ["--ndat", "20", "--statistic", "utility", "--nsam", "200", "--nrol", "300"]
JOB += ["--eval-episodes", "100"]


@pytest.fixture
def plugin_path(monkeypatch, tmp_path):
    """The test tree on PYTHONPATH, and a fake installed package with an entry point."""
    dist = tmp_path / "site" / "drift_plugin-1.0.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: drift-plugin\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(f"[abcrl.simulators]\ndrift-walk = {PLUGIN}\n")
    path = os.pathsep.join([str(TESTS), str(tmp_path / "site")])
    monkeypatch.setenv("PYTHONPATH", path)
    return path


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*ABCRL, *args], capture_output=True, text=True, timeout=300)


def test_a_plugin_by_import_path_runs_on_a_local_cluster_as_in_solve(plugin_path):
    solved = cli("solve", "--env", PLUGIN, *JOB, "--json")
    assert solved.returncode == 0, solved.stderr
    ran = cli("run", "--env", PLUGIN, *JOB, "--json", "--no-journal")
    assert ran.returncode == 0, ran.stderr
    a, b = json.loads(solved.stdout), json.loads(ran.stdout)
    same_answer(a, b)
    assert a["env"] == "drift-walk"
    assert a["values"]["abc_lspi"] > a["values"]["random"] + 10  # planning in it works


def test_a_plugin_by_entry_point_name(plugin_path):
    assert "drift-walk" not in envs.names()  # not registered: found through the entry point
    by_name = cli("solve", "--env", "drift-walk", *JOB, "--json")
    by_path = cli("solve", "--env", PLUGIN, *JOB, "--json")
    assert by_name.returncode == 0, by_name.stderr
    assert json.loads(by_name.stdout)["accepted"] == json.loads(by_path.stdout)["accepted"]


def test_a_module_not_on_the_allow_list_is_refused_before_import():
    # tests/ is on pytest's pythonpath: only the allow-list stands in the way.
    sys.modules.pop("plugins.drift", None)
    with pytest.raises(envs.SimulatorNotAllowed, match=r"start the worker with --allow plugins"):
        envs.make(PLUGIN, envs.BUILT_INS)
    assert "plugins.drift" not in sys.modules
    assert envs.Allow(("plugins",)).permits("plugins.drift")
    assert not envs.Allow(("plugins",)).permits("pluginsx.drift")
    assert envs.make(PLUGIN, envs.Allow(("plugins.drift",))).name == "drift-walk"


@pytest.mark.parametrize("role", ["sampler", "planner"])
def test_a_worker_refuses_a_job_naming_a_module_it_does_not_allow(
    role, plugin_path, monkeypatch, tmp_path
):
    marker = tmp_path / "imported"
    c = Cluster(tmp_path)
    try:
        monkeypatch.setenv("ABCRL_TEST_IMPORT_MARKER", str(marker))  # the workers only
        allow = ["--allow", "plugins"]
        sampler = c.sampler("s-1") if role == "sampler" else c._start(
            ["sampler", "--connect", c.endpoint, "--name", "s-1", *allow], "s-1"
        )  # fmt: skip
        planner = c.planner("p-1") if role == "planner" else c._start(
            ["planner", "--connect", c.endpoint, "--name", "p-1", *allow], "p-1"
        )  # fmt: skip
        monkeypatch.delenv("ABCRL_TEST_IMPORT_MARKER")
        run = c.run(["--env", PLUGIN, *JOB, "--no-journal", "--timeout", "20"])
        assert run.finish(timeout=120) == 1
        last = run.lines[-1]
        assert f"every {role} refused job" in last, "".join(run.lines[-5:])
        assert f"simulator '{PLUGIN}' (module plugins.drift) is not allowed here" in last
        assert "start the worker with --allow plugins.drift" in last
        refuser = sampler if role == "sampler" else planner
        assert any("refusing job" in x for x in refuser.lines)
        if role == "sampler":
            assert not marker.exists()  # the refusing sampler never imported the module
    finally:
        c.stop()


def test_a_mixed_cluster_runs_the_job_on_the_workers_that_allow_it(plugin_path, tmp_path):
    """One sampler allows the plugin, one does not: the job finishes, the refusal is reported."""
    solved = cli("solve", "--env", PLUGIN, *JOB, "--json")
    assert solved.returncode == 0, solved.stderr
    c = Cluster(tmp_path)
    try:
        c.sampler("s-strict")  # built-ins only
        c.sampler("s-open", "--allow", "plugins")
        c.planner("p-1", "--allow", "plugins")
        run = c.run(["--env", PLUGIN, *JOB, "--no-journal", "--timeout", "20"])
        out = run.json(timeout=180)
    finally:
        c.stop()
    same_answer(json.loads(solved.stdout), out)
    assert list(out["refused"]) == ["s-strict"]
    assert "(module plugins.drift) is not allowed here" in out["refused"]["s-strict"]
    assert out["workers"]["s-open"]["tickets"] == out["tickets_simulated"]
    assert out["workers"].get("s-strict", {"tickets": 0})["tickets"] == 0
