"""Logs whose episodes were cut short (ended before H without terminating).

Found by a new user's trial: a log of 200-step episodes was compared with simulated
episodes of H = 459 steps, and the answer was silently wrong (its posterior at the
prior's edge, ABC-LSPI worse than the random policy). ABC now simulates episodes of
the step count the log cut its episodes at, and refuses a log cut at several.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from abcrl import envs
from abcrl.files.datafile import DataFileError, load_history, save_history
from abcrl.history import join
from abcrl.rollout import log_horizon
from abcrl.sequential import SolveSettings, observe, ticket_job

ABCRL = [sys.executable, "-m", "abcrl"]
H, GAMMA = SolveSettings().horizon, SolveSettings().gamma


def test_the_horizon_is_the_step_count_the_log_cut_its_episodes_at():
    terminal = np.array([False, False, True])
    assert log_horizon(np.array([459, 459, 120]), terminal, 459) == 459  # whole episodes
    assert log_horizon(np.array([200, 200, 120]), terminal, 459) == 200
    with pytest.raises(ValueError, match=r"at 2 different step counts \(150, 200\)"):
        log_horizon(np.array([200, 150, 120]), terminal, 459)
    with pytest.raises(ValueError, match=r"cuts episodes at 200 .* episode 2 runs 300"):
        log_horizon(np.array([200, 200, 300]), terminal, 459)


def test_abc_simulates_a_cut_logs_episodes_as_long_as_the_log_cut_them(tmp_path):
    sim = envs.make("mountain-car")
    cut = observe(sim, 20, 3, horizon=60, gamma=GAMMA)  # a log cut at 60 steps
    assert set(cut.length[~cut.terminated]) == {60}  # some reach the goal before
    save_history(tmp_path / "cut.jsonl", cut)
    notes: list[str] = []
    data = load_history(tmp_path / "cut.jsonl", sim, gamma=GAMMA, horizon=H, notes=notes)
    assert "cut at 60 steps, not terminal: ABC simulates 60-step episodes" in notes[-1]
    for statistic in ("utility", "features"):
        job = ticket_job(sim, data, SolveSettings(n_dat=20, statistic=statistic))
        assert job.horizon == 60
    whole = observe(sim, 20, 3, horizon=H, gamma=GAMMA)
    assert ticket_job(sim, whole, SolveSettings(n_dat=20, statistic="utility")).horizon == H

    save_history(tmp_path / "mixed.jsonl", join([cut, observe(sim, 5, 4, horizon=80,
                                                              gamma=GAMMA)]))  # fmt: skip
    with pytest.raises(DataFileError, match=r"mixed\.jsonl: the log's episodes stop without"):
        load_history(tmp_path / "mixed.jsonl", sim, gamma=GAMMA, horizon=H)
    proc = subprocess.run([*ABCRL, "solve", "--env", "mountain-car", "--data",
                           str(tmp_path / "mixed.jsonl")], capture_output=True, text=True,
                          timeout=60)  # fmt: skip
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "at 2 different step counts (60, 80)" in proc.stderr
    check = subprocess.run([*ABCRL, "data", "check", "--env", "mountain-car",
                            str(tmp_path / "cut.jsonl"), "--json"], capture_output=True,
                           text=True, timeout=60, check=True)  # fmt: skip
    assert '"abc_horizon": 60' in check.stdout


def test_data_join_refuses_logs_cut_at_two_lengths_as_check_would(tmp_path):
    """Each file alone is cut at one length; joined, they were written and exit 0, and
    data check and solve then refused the joined log."""
    import json

    for name, steps in (("a.jsonl", 5), ("b.jsonl", 7)):
        states = [[0.1 * i, 0.0] for i in range(steps + 1)]
        ep = {"states": states, "actions": [0] * steps, "rewards": [0.0] * steps,
              "terminal": False}  # fmt: skip
        (tmp_path / name).write_text(json.dumps(ep) + "\n")
    out = subprocess.run(
        [*ABCRL, "data", "join", "--env", "pendulum", "a.jsonl", "b.jsonl", "--out", "j.npz"],
        capture_output=True, text=True, cwd=tmp_path, timeout=120,
    )  # fmt: skip
    assert out.returncode == 2, out.stderr
    assert out.stderr.startswith("abcrl data join: the joined log: the log's episodes stop")
    assert not (tmp_path / "j.npz").exists()
