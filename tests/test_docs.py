"""docs/simulators.md's worked example, run as a new user would: its code and its commands."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

DOC = (Path(__file__).resolve().parents[1] / "docs" / "simulators.md").read_text()
PYTHON = re.findall(r"```python\n(.*?)```", DOC, re.S)
SECTIONS = re.split(r"\n## ", DOC)
ABCRL = [sys.executable, "-m", "abcrl"]


def commands(heading: str) -> list[list[str]]:
    """The ``abcrl …`` lines of a section's sh blocks, comments dropped."""
    (section,) = [s for s in SECTIONS if s.startswith(heading)]
    lines = []
    for block in re.findall(r"```sh\n(.*?)```", section, re.S):
        for line in block.splitlines():
            line = line.split("#")[0].strip()
            if line.startswith("abcrl "):
                lines.append(shlex.split(line)[1:])
    return lines


@pytest.fixture
def project(tmp_path):
    """The user's directory: mysim.py as the page gives it, on PYTHONPATH."""
    (tmp_path / "mysim.py").write_text(PYTHON[0])
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    return tmp_path, env


def abcrl(args: list[str], cwd: Path, env: dict) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        [*ABCRL, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, f"abcrl {shlex.join(args)}: {proc.stderr}"
    return proc


def test_the_page_runs_as_written_from_the_class_to_the_pictures(project):
    cwd, env = project
    run = commands("2. Run it in one process") + commands("3. Look at the posterior")
    assert [a[0] for a in run] == ["solve", "data", "data", "run", "solve", "report"]
    outs = [abcrl([*a, "--no-journal"] if a[0] == "run" else a, cwd, env) for a in run]
    out = {a[0]: o for a, o in zip(run, outs, strict=True)}  # the last of each command
    first = outs[0].stdout  # the page: ABC-LSPI ≈ −3, random ≈ −28
    abc_lspi = float(re.search(r"ABC-LSPI\s+(\S+)", first).group(1))
    random = float(re.search(r"random policy\s+(\S+)", first).group(1))
    assert abc_lspi > -10 and random < -20, first
    for name in ("posterior-marginals", "posterior-pairs", "rounds", "distances", "policy"):
        assert (cwd / "walk" / f"{name}.png").stat().st_size > 1000
    # what the page says the report shows: drift close to θ*, from a real sample
    m = re.search(r"posterior sample: (\d+) accepted θ", out["report"].stdout)
    assert m and int(m.group(1)) >= 20, out["report"].stdout
    drift = re.search(r"drift\s+mean (\S+)\s+sd (\S+)", out["report"].stdout)
    assert abs(float(drift.group(1)) - 0.02) < 0.005 and float(drift.group(2)) < 0.0058


def test_the_pages_own_prior_is_the_one_a_job_uses(project):
    cwd, env = project
    imports, method = PYTHON[1].split("\n\n", 1)
    source = PYTHON[0].replace("import numpy as np\n", f"import numpy as np\n{imports}\n")
    (cwd / "mysim.py").write_text(source.rstrip() + "\n\n" + method)
    described = abcrl(["envs", "--env", "mysim:DriftWalk"], cwd, env).stdout
    assert "drift    θ*=0.02     prior U(0, 0.05)" in described
    assert "noise    θ*=0.05     prior U(0.01, 0.1)" in described


def test_envs_lists_the_built_ins_and_describes_a_users_class(project):
    cwd, env = project
    listed = abcrl(["envs"], cwd, env).stdout
    assert "pendulum: 3 actions" in listed and "mountain-car: 3 actions" in listed
    described = abcrl(["envs", "--env", "mysim:DriftWalk"], cwd, env).stdout
    assert described.startswith("drift-walk: 3 actions, state (x)")
    assert "prior U(0.01, 0.03)" in described  # the inherited default: [θ*/2, 3θ*/2]
    missing = subprocess.run(
        [*ABCRL, "envs", "--env", "nosuch:Thing"], capture_output=True, text=True, timeout=60
    )
    assert missing.returncode == 2
    assert "cannot load simulator 'nosuch:Thing'" in missing.stderr
