"""Job files: every error example in docs/job-files.md, and jobs that run the same from a file."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ABCRL = [sys.executable, "-m", "abcrl"]
DOC = Path(__file__).resolve().parents[1] / "docs" / "job-files.md"
EXAMPLES = re.findall(r"```toml\n# error: (.*?)\n(.*?)```", DOC.read_text(), re.S)

JOB = """simulator = "pendulum"
seed = 3
n_dat = 20
[statistic]
name = "utility"
[abc]
n_sam = 300
[lspi]
n_rol = 300
[evaluation]
episodes = 50
"""
FLAGS = ["--env", "pendulum", "--seed", "3", "--ndat", "20", "--statistic", "utility"]
FLAGS += ["--nsam", "300", "--nrol", "300", "--eval-episodes", "50"]


def abcrl(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([*ABCRL, *args], capture_output=True, text=True, timeout=300, cwd=cwd)


def test_the_docs_have_error_examples():
    assert len(EXAMPLES) >= 16


@pytest.mark.parametrize(("message", "toml"), EXAMPLES, ids=[m[:40] for m, _ in EXAMPLES])
def test_every_documented_job_file_error(tmp_path, message, toml):
    path = tmp_path / "job.toml"
    path.write_text(toml)
    proc = abcrl("solve", "job.toml", cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0] == "abcrl solve: " + message.replace("DIR/", f"{tmp_path}/")


def test_a_job_file_gives_the_answer_of_the_same_flags(tmp_path):
    (tmp_path / "job.toml").write_text(JOB)
    from_file = json.loads(abcrl("solve", str(tmp_path / "job.toml"), "--json").stdout)
    from_flags = json.loads(abcrl("solve", *FLAGS, "--json").stdout)
    for key in ("accepted", "values", "epsilon", "policy", "seed", "n_dat"):
        assert from_file[key] == from_flags[key], key


def test_flags_override_the_file(tmp_path):
    (tmp_path / "job.toml").write_text(JOB)
    out = json.loads(abcrl("solve", str(tmp_path / "job.toml"), "--seed", "5", "--json").stdout)
    ref = json.loads(abcrl("solve", *FLAGS[:2], "--seed", "5", *FLAGS[4:], "--json").stdout)
    assert out["seed"] == 5 and out["accepted"] == ref["accepted"]


def test_a_file_may_leave_the_simulator_and_the_data_to_the_flags(tmp_path):
    settings = "\n".join(line for line in JOB.splitlines() if not line.startswith(("sim", "n_dat")))
    (tmp_path / "settings.toml").write_text(settings)
    proc = abcrl("solve", str(tmp_path / "settings.toml"), "--env", "pendulum", "--ndat", "20",
                 "--json")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    from_flags = json.loads(abcrl("solve", *FLAGS, "--json").stdout)
    assert json.loads(proc.stdout)["accepted"] == from_flags["accepted"]
    alone = abcrl("solve", str(tmp_path / "settings.toml"), "--ndat", "20")  # no simulator
    assert alone.returncode == 2 and alone.stderr.strip().endswith(
        'simulator is missing (e.g. simulator = "pendulum") (or --env)'
    )
    (tmp_path / "both.toml").write_text('data = "h.jsonl"\n' + JOB)  # n_dat and data
    both = abcrl("solve", str(tmp_path / "both.toml"), "--ndat", "20")
    assert both.returncode == 2 and "give exactly one of n_dat" in both.stderr, both.stderr


def test_a_job_files_prior_and_data_reach_the_cluster(tmp_path):
    names = ["m", "M", "l", "g", "noise", "dt"]
    star = [2.0, 8.0, 0.5, 9.8, 0.01, 0.01]
    prior = "".join(
        f'[prior.{n}]\ndist = "uniform"\nargs = {{ loc = {0.9 * t}, scale = {0.2 * t} }}\n'
        for n, t in zip(names, star, strict=True)
    )
    abcrl("data", "generate", "--env", "pendulum", "--ndat", "20", "--out",
          str(tmp_path / "h.jsonl"))  # fmt: skip
    job = JOB.replace("n_dat = 20", 'data = "h.jsonl"') + prior
    (tmp_path / "job.toml").write_text(job)
    solved = abcrl("solve", str(tmp_path / "job.toml"), "--json")
    ran = abcrl("run", str(tmp_path / "job.toml"), "--json", "--no-journal")
    assert solved.returncode == 0 and ran.returncode == 0, solved.stderr + ran.stderr
    a, b = json.loads(solved.stdout), json.loads(ran.stdout)
    assert a["accepted"] == b["accepted"] and a["values"] == b["values"]
    theta = np.array(a["accepted"]["theta"])
    assert np.all(theta >= 0.9 * np.array(star) - 1e-12)  # drawn from the file's prior
    assert np.all(theta <= 1.1 * np.array(star) + 1e-12)
    assert a["n_dat"] == 20


def test_prior_tables_in_any_order_are_put_in_the_simulators_order(tmp_path):
    from abcrl import envs
    from abcrl.files.jobfile import check_prior, load_job

    sim = envs.make("pendulum")
    tables = "".join(
        f'[prior.{name}]\ndist = "uniform"\nargs = {{ loc = {i + 1.0}, scale = 0.5 }}\n'
        for i, name in reversed(list(enumerate(sim.param_names)))
    )
    (tmp_path / "job.toml").write_text(f'simulator = "pendulum"\nn_dat = 5\n{tables}')
    job = load_job(tmp_path / "job.toml")
    assert job.prior.names == tuple(reversed(sim.param_names))
    prior = check_prior(job.prior, sim)
    assert prior.names == sim.param_names
    low, high = prior.support()
    np.testing.assert_allclose(low, np.arange(6) + 1.0)
    np.testing.assert_allclose(high, np.arange(6) + 1.5)


def test_flags_are_checked_together_not_one_by_one():
    """Each flag used to be applied, and checked, before the next: --nsam 400000 was judged
    beside the default 30 rounds (12,000,000 tickets, over the limit) before --max-rounds 1
    replaced them."""
    from argparse import Namespace

    from abcrl.cli.jobs import with_flags
    from abcrl.rejection import AbcSettings
    from abcrl.sequential import SolveSettings

    st = with_flags(SolveSettings(), Namespace(nsam=400_000, max_rounds=1, epsilon=1e300))
    assert (st.abc.n_sam, st.abc.max_rounds, st.abc.epsilon) == (400_000, 1, 1e300)
    file = SolveSettings(statistic="utility", abc=AbcSettings(n_sam=100, accept=50, nearest=True))
    st = with_flags(file, Namespace(nsam=20, accept=10, seed=4))
    assert (st.abc.n_sam, st.abc.accept, st.seed) == (20, 10, 4)
    with pytest.raises(ValueError, match="accept = 30"):
        with_flags(file, Namespace(nsam=20, accept=30))  # the whole result is still checked


def test_flags_are_judged_with_the_file_not_after_it(tmp_path):
    """hoeffding with the nearest rule is refused; the file's half of it, with the flag
    replacing the other half, is a valid job (it was refused for the file alone)."""
    job = tmp_path / "job.toml"
    job.write_text(
        'simulator = "pendulum"\nn_dat = 5\n[statistic]\nname = "hoeffding"\n'
        "[abc]\nnearest = true\naccept = 5\nn_sam = 50\n[lspi]\nn_rol = 50\n"
        "[evaluation]\nepisodes = 5\n"
    )
    solve = [*ABCRL, "solve", str(job)]
    alone = subprocess.run(solve, capture_output=True, text=True, timeout=120)
    assert alone.returncode == 2 and "the nearest rule with the hoeffding statistic" in alone.stderr
    fixed = subprocess.run([*solve, "--statistic", "utility"], capture_output=True, text=True,
                           timeout=120)  # fmt: skip
    assert fixed.returncode == 0, fixed.stderr


def test_an_empty_gymnasium_table_of_another_simulator_is_refused_as_a_full_one(tmp_path):
    from abcrl.files.jobfile import JobFileError, load_job

    path = tmp_path / "job.toml"
    path.write_text('simulator = "pendulum"\nn_dat = 5\n[gymnasium]\n')
    with pytest.raises(JobFileError, match="a \\[gymnasium\\] table configures a gymnasium:ID"):
        load_job(path)
