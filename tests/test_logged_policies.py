"""Logs from known policies: the policy kinds, the data format's version 2, the commands.

ABC still simulates only the random logged policy; a history of another is
refused with one line rather than treated as random.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from abcrl import envs
from abcrl.allow import Allow, NotAllowed
from abcrl.basis import RBFBasis
from abcrl.files.datafile import DataFileError, load_history, save_history
from abcrl.policies import (
    EpsilonGreedyPolicy,
    LinearGreedyPolicy,
    RandomPolicy,
    policy_from_dict,
)
from abcrl.solve import SolveSettings, observe, ticket_job

ABCRL = [sys.executable, "-m", "abcrl"]
H, GAMMA = SolveSettings().horizon, SolveSettings().gamma


def greedy(sim) -> LinearGreedyPolicy:
    low, high = sim.state_bounds(sim.theta_star_array())
    basis = RBFBasis(low, high, 2)
    w = np.random.default_rng(0).normal(size=(sim.n_actions, basis.n_features))
    return LinearGreedyPolicy(basis, w)


def test_epsilon_greedy_is_its_base_at_0_uniform_at_1_and_reproducible_per_row():
    sim = envs.make("mountain-car")
    base = greedy(sim)
    states = np.random.default_rng(1).uniform(-1, 0.5, (4000, 2)) * [1, 0.1]
    u = np.random.default_rng(2).random((4000, 2))
    assert np.array_equal(EpsilonGreedyPolicy(base, 0.0).act(states, u), base.act(states))
    mixed = EpsilonGreedyPolicy(base, 1.0).act(states, u)
    assert abs(np.bincount(mixed, minlength=3) / 4000 - 1 / 3).max() < 0.03
    half = EpsilonGreedyPolicy(base, 0.5)
    assert np.array_equal(half.act(states[:10], u[:10]), half.act(states, u)[:10])
    with pytest.raises(ValueError, match=r"epsilon must be a finite number in \[0, 1\]"):
        EpsilonGreedyPolicy(base, 1.5)


def test_every_kind_round_trips_through_plain_data():
    sim = envs.make("mountain-car")
    for pol in (RandomPolicy(3), greedy(sim), EpsilonGreedyPolicy(greedy(sim), 0.1)):
        again = policy_from_dict(json.loads(json.dumps(pol.to_dict())))
        assert again.to_dict() == pol.to_dict()
    with pytest.raises(ValueError, match="unknown policy kind 'lookup'"):
        policy_from_dict({"kind": "lookup"})


def test_a_users_policy_class_loads_only_where_its_module_is_allowed():
    d = {"kind": "plugins.drift:PushRight", "params": {"p": 0.7}}
    sys.modules.pop("plugins.drift", None)
    with pytest.raises(NotAllowed, match=r"start the worker with --allow plugins\.drift"):
        policy_from_dict(d, Allow())
    assert "plugins.drift" not in sys.modules  # refused before the import
    pol = policy_from_dict(d, Allow(("plugins",)))
    assert pol.to_dict() == d


@pytest.mark.parametrize("suffix", [".npz", ".jsonl"])
def test_a_history_keeps_its_policies_and_which_episode_is_whose(tmp_path, suffix):
    sim = envs.make("mountain-car")
    pol = EpsilonGreedyPolicy(greedy(sim), 0.2)
    data = observe(sim, 6, 3, horizon=H, gamma=GAMMA, policy=pol)
    path = tmp_path / f"log{suffix}"
    save_history(path, data)
    back = load_history(path, sim, gamma=GAMMA)
    assert [p.to_dict() for p in back.policies] == [pol.to_dict()]
    assert back.policy.tolist() == [0] * 6
    assert np.array_equal(back.utility, data.utility)


def test_a_version_1_file_is_of_the_random_policy(tmp_path):
    path = tmp_path / "old.jsonl"
    path.write_text(
        json.dumps(
            {
                "states": [[-0.5, 0.0], [-0.5, 0.0]],
                "actions": [1],
                "rewards": [-1],
                "terminal": False,
            }
        )
        + "\n"
    )
    back = load_history(path, envs.make("mountain-car"), gamma=GAMMA)
    assert [p.to_dict() for p in back.policies] == [{"kind": "random", "n_actions": 3}]


def test_a_bad_policy_in_a_history_is_one_line(tmp_path):
    sim = envs.make("mountain-car")
    data = observe(sim, 2, 3, horizon=H, gamma=GAMMA)
    path = tmp_path / "log.jsonl"
    save_history(path, data)
    lines = path.read_text().splitlines()
    path.write_text("\n".join([lines[0], lines[1].replace('"policy": 0', '"policy": 4'), lines[2]]))
    with pytest.raises(DataFileError, match=r"policy 4; the file lists 1"):
        load_history(path, sim, gamma=GAMMA)
    path.write_text("\n".join([lines[0].replace('"n_actions": 3', '"n_actions": 5'), *lines[1:]]))
    with pytest.raises(DataFileError, match="policy 0 has 5 actions; mountain-car has 3"):
        load_history(path, sim, gamma=GAMMA)


def test_abc_refuses_a_history_it_would_simulate_under_the_wrong_policy():
    sim = envs.make("mountain-car")
    data = observe(sim, 4, 3, horizon=H, gamma=GAMMA, policy=greedy(sim))
    with pytest.raises(ValueError, match="4 episodes of the history come from a linear-greedy"):
        ticket_job(sim, data, SolveSettings(n_dat=4))


def test_data_generate_logs_a_solved_policy_and_check_counts_episodes_per_policy(tmp_path):
    def abcrl(*args):
        return subprocess.run([*ABCRL, *args], capture_output=True, text=True, cwd=tmp_path)

    job = ["--env", "mountain-car", "--ndat", "5", "--nsam", "50", "--nrol", "200"]
    assert abcrl("solve", *job, "--eval-episodes", "5", "--out", "out").returncode == 0
    policy = ["--policy", "out/policy.npz", "--policy-epsilon", "0.1"]
    made = abcrl(
        "data", "generate", "--env", "mountain-car", "--ndat", "7", *policy, "--out", "log.npz"
    )
    assert made.returncode == 0, made.stderr
    check = abcrl("data", "check", "log.npz", "--env", "mountain-car", "--json")
    assert json.loads(check.stdout)["policies"] == [{"policy": "epsilon-greedy", "episodes": 7}]
    refused = abcrl("solve", "--env", "mountain-car", "--data", "log.npz")
    assert refused.returncode == 2
    assert "simulates the uniformly random logged policy only" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1
