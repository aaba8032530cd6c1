"""Workers running other abcrl code refuse a job rather than mix their numbers into it."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from cluster import ABCRL, Cluster, same_answer

import abcrl
import abcrl.services
from abcrl.code_id import code_id, mismatch

JOB = ["--env", "pendulum", "--ndat", "10", "--statistic", "utility", "--nsam", "100"]
JOB += ["--nrol", "200", "--eval-episodes", "30", "--seed", "3"]


def installed_copy(root: Path) -> Path:
    """abcrl laid out as a wheel installs it (abcrl/services inside abcrl), in ``root``."""
    pkg = root / "abcrl"
    skip = shutil.ignore_patterns("__pycache__")
    shutil.copytree(Path(abcrl.__file__).parent, pkg, ignore=skip)
    shutil.copytree(Path(abcrl.services.__file__).parent, pkg / "services", ignore=skip)
    return pkg


@pytest.fixture(scope="module")
def other_code(tmp_path_factory) -> Path:
    """A copy of abcrl (services included) with one docstring edited: other code."""
    root = tmp_path_factory.mktemp("other-abcrl")
    lspi = installed_copy(root) / "lspi.py"
    lspi.write_text(lspi.read_text().replace("as abcrl plans.", "as abcrl plans (edited)."))
    return root


def code_of(pythonpath: Path) -> str:
    out = subprocess.run(
        [sys.executable, "-c", "from abcrl.code_id import code_id; print(code_id())"],
        capture_output=True, text=True, check=True, env={"PYTHONPATH": str(pythonpath)},
    )  # fmt: skip
    return out.stdout.strip()


def test_the_code_id_names_the_sources_and_an_edit_changes_it(other_code, tmp_path):
    """The same sources give the same id however they are laid out (this checkout has
    services/ beside src/abcrl, a wheel has abcrl/services: found by a helper, whose
    unedited copy was refused); one edited docstring gives another."""
    installed_copy(tmp_path)
    assert code_of(tmp_path) == code_id()
    assert code_of(other_code) != code_id()
    assert mismatch(code_id(), "sampler") is None
    why = mismatch("0123456789abcdef", "planner")
    assert f"abcrl code 0123456789abcdef, this planner {code_id()}" in why
    version = subprocess.run([*ABCRL, "--version"], capture_output=True, text=True, check=True)
    assert version.stdout.strip().endswith(f", code {code_id()}")  # what a user compares


def test_a_sampler_running_other_code_refuses_and_the_job_runs_on_the_others(
    other_code, tmp_path, monkeypatch
):
    solved = subprocess.run([*ABCRL, "solve", *JOB, "--json"], capture_output=True, text=True)
    assert solved.returncode == 0, solved.stderr
    c = Cluster(tmp_path)
    try:
        monkeypatch.setenv("PYTHONPATH", str(other_code))  # this worker only
        other = c.sampler("s-other")
        monkeypatch.delenv("PYTHONPATH")
        c.sampler("s-same")
        c.planner("p-1")
        out = c.run([*JOB, "--no-journal", "--timeout", "30"]).json(timeout=180)
    finally:
        c.stop()
    same_answer(json.loads(solved.stdout), out)
    assert list(out["refused"]) == ["s-other"]
    assert f"this sampler {code_of(other_code)}" in out["refused"]["s-other"]
    assert out["workers"]["s-same"]["tickets"] == out["tickets_simulated"]
    assert any("refusing job" in line for line in other.lines)
    assert any(f"ready (abcrl code {code_of(other_code)})" in line for line in other.lines)


def test_a_planner_running_other_code_refuses_to_plan(other_code, tmp_path, monkeypatch):
    c = Cluster(tmp_path)
    try:
        c.sampler("s-1")
        monkeypatch.setenv("PYTHONPATH", str(other_code))
        c.planner("p-other")
        monkeypatch.delenv("PYTHONPATH")
        run = c.run([*JOB, "--no-journal", "--timeout", "30", "--plan-timeout", "30"])
        assert run.finish(timeout=180) == 1
    finally:
        c.stop()
    last = run.lines[-1]
    assert "every planner refused job" in last, "".join(run.lines[-5:])
    assert f"this planner {code_of(other_code)}" in last


def test_a_worker_keeps_the_code_id_of_the_sources_it_started_with(tmp_path, monkeypatch):
    """A worker started before its host's files changed runs the old code: it must not
    take the new id from the files at its first job (found by a helper: a sampler
    started before an edit took the job and mixed old numbers into it)."""
    lspi = installed_copy(tmp_path / "stale") / "lspi.py"
    original = lspi.read_text()
    lspi.write_text(original.replace("as abcrl plans.", "as abcrl plans (edited)."))
    c = Cluster(tmp_path)
    try:
        monkeypatch.setenv("PYTHONPATH", str(tmp_path / "stale"))
        c.sampler("s-stale")  # imports the edited code
        monkeypatch.delenv("PYTHONPATH")
        lspi.write_text(original)  # the files now match this checkout; its memory does not
        c.sampler("s-same")
        c.planner("p-1")
        out = c.run([*JOB, "--no-journal", "--timeout", "30"]).json(timeout=180)
    finally:
        c.stop()
    assert list(out["refused"]) == ["s-stale"]


def test_a_journal_or_an_experiment_of_other_code_is_not_taken_as_this_codes(tmp_path):
    """Found by a helper: `abcrl online --resume` took a finished round journaled by
    other code as its own, and `experiment offline` added new rows to another code's
    runs.csv. Both are refused now, naming the two ids."""
    from abcrl import envs
    from abcrl.experiments.offline import OtherSetup, check_same_setup
    from abcrl.files.journal import JournaledJob, JournalError
    from abcrl.net.jobspec import job_to_wire
    from abcrl.net.messages import encode
    from abcrl.sequential import SolveSettings, ticket_job
    from abcrl.services.coordinator.api import check_same_code

    job = ticket_job(envs.make("pendulum"), 50.0, SolveSettings(n_dat=5, statistic="utility"))
    ours = job_to_wire("job-1", job)
    check_same_code(JournaledJob("job-1", encode("job_spec", ours), {}, True, {}, None))
    theirs = encode("job_spec", {**ours, "code": "0123456789abcdef"})
    with pytest.raises(JournalError, match=f"code 0123456789abcdef, this is {code_id()}"):
        check_same_code(JournaledJob("job-1", theirs, {}, True, {}, None))

    check_same_setup(tmp_path, env="pendulum", seed=1, options={"runs": 2})
    setup = tmp_path / "experiment.json"
    setup.write_text(setup.read_text().replace(code_id(), "0123456789abcdef"))
    with pytest.raises(OtherSetup, match="holds runs of abcrl code 0123456789abcdef"):
        check_same_setup(tmp_path, env="pendulum", seed=1, options={"runs": 2})
    setup.unlink()  # runs of before experiment.json (docs/results'): whose, unknown
    (tmp_path / "runs.csv").write_text("env,statistic,n_dat,run\npendulum,utility,1,0\n")
    with pytest.raises(OtherSetup, match=r"holds runs\.csv but no experiment\.json"):
        check_same_setup(tmp_path, env="pendulum", seed=1, options={"runs": 2})
