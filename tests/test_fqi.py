"""Fitted Q-iteration: its values, its trees as plain arrays, its wire form and its limits."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from cluster import ABCRL
from sklearn.ensemble import ExtraTreesRegressor
from test_value_iteration import Chain, _raw, every_form

from abcrl import envs
from abcrl.forest import Forest, from_trees
from abcrl.fqi import FqiSettings, MissingDependency, fqi, require_sklearn
from abcrl.net.codec import ProtocolError
from abcrl.net.messages import decode, policy_fields, policy_of
from abcrl.planning import evaluate, plan_model
from abcrl.policies import ForestGreedyPolicy, RandomPolicy, policy_from_dict
from abcrl.rollout import episodes_in_model
from abcrl.seeding import Purpose, stream
from abcrl.sequential import SolveSettings
from abcrl.value_iteration import GridSettings

SMALL = FqiSettings(samples=3000, trees=6, refits=2)


def _chain_transitions():
    sim = Chain()
    ep = episodes_in_model(
        sim, np.array([1.0]), 4000, RandomPolicy(2), stream(0, Purpose.PLAN),
        horizon=20, gamma=0.5, start="uniform", record=True,
    )  # fmt: skip
    return ep.transitions


def test_fqi_finds_the_optimal_values_of_a_small_mdp():
    # γ = 0.5, steps of 1 on [0, 4]: from 0.5 left ends paying 0.5, right reaches 1.5,
    # worth 0.25, so 0.125; from 2.5 right reaches 3.5 (worth 1), 0.5; from 3.5 right pays 1.
    res = fqi(_chain_transitions(), 2, 0.5, FqiSettings(samples=6000, trees=10),
              np.random.default_rng(0))  # fmt: skip
    assert res.converged
    states = np.array([[0.5], [2.5], [3.5]])
    np.testing.assert_allclose(
        res.policy.q_values(states), [[0.5, 0.125], [0.125, 0.5], [0.25, 1.0]], atol=0.02
    )
    assert res.policy.act(states).tolist() == [0, 1, 1]


def test_the_arrays_reach_the_leaves_scikit_learns_trees_reach():
    rng = np.random.default_rng(3)
    x = np.column_stack([rng.normal(size=(2000, 2)) * [1.0, 1e-3], rng.integers(0, 3, 2000)])
    y = np.sin(3 * x[:, 0]) + 1e3 * x[:, 1] + x[:, 2]
    model = ExtraTreesRegressor(n_estimators=5, min_samples_leaf=2, random_state=0).fit(x, y)
    trees = [t.tree_ for t in model.estimators_]
    forest = from_trees(
        3, [t.children_left for t in trees], [t.children_right for t in trees],
        [t.feature for t in trees], [t.threshold for t in trees],
        [t.value[:, 0, 0] for t in trees],
    )  # fmt: skip
    probe = np.column_stack([rng.normal(size=(3000, 2)) * [1.0, 1e-3], rng.integers(0, 3, 3000)])
    np.testing.assert_allclose(forest.predict(probe), model.predict(probe), rtol=0, atol=1e-12)
    # every right child follows its left one, after its parent
    inner = forest.nodes[:, 0] >= 0
    assert np.all(forest.nodes[inner, 2] > np.flatnonzero(inner))


def test_the_same_request_gives_the_same_trees_and_a_row_acts_as_in_any_batch():
    sim = envs.make("pendulum")
    how = dict(planner="fqi", n_rol=200, horizon=100, seed=3, fqi=SMALL)
    a = plan_model(sim, sim.theta_star_array(), **how)
    b = plan_model(sim, sim.theta_star_array(), **how)
    assert a.policy.forest.nodes.tobytes() == b.policy.forest.nodes.tobytes()
    states = np.random.default_rng(1).uniform(-1, 1, (500, 2))
    whole = a.policy.act(states)
    rows = [int(a.policy.act(states[i : i + 1])[0]) for i in range(0, 500, 37)]
    assert rows == whole[::37].tolist()
    pooled = plan_model(sim, np.vstack([sim.theta_star_array()] * 2), **how)
    assert pooled.policy.forest.nodes.shape[1] == 3  # pooled rollouts plan too


def test_fqi_balances_the_true_pendulum():
    sim = envs.make("pendulum")
    res = plan_model(sim, sim.theta_star_array(), planner="fqi", n_rol=500, horizon=459,
                     seed=1, fqi=FqiSettings(samples=4000, trees=8, refits=3))  # fmt: skip
    value = evaluate(sim, res.policy, episodes=20, horizon=300, gamma=0.99, seed=7)
    random = evaluate(sim, RandomPolicy(3), episodes=20, horizon=300, gamma=0.99, seed=7)
    assert value > 90 > 20 > random


def test_a_forest_policy_travels_bit_for_bit_in_every_form():
    sim = envs.make("mountain-car")
    res = plan_model(sim, sim.theta_star_array(), planner="fqi", n_rol=50, horizon=100,
                     seed=0, fqi=SMALL)  # fmt: skip
    pol = res.policy
    for back in every_form(res):
        assert isinstance(back, ForestGreedyPolicy) and back.n_actions == 3
        assert back.forest.nodes.tobytes() == pol.forest.nodes.tobytes()
        assert back.forest.roots.tolist() == pol.forest.roots.tolist()


def _leaf_forest(**change) -> dict:
    # one tree: x0 ≤ 0 goes to row 1 (value 1), else row 2 (value 2)
    d = {"inputs": 2, "roots": [0], "nodes": [[0, 0.0, 1], [-1, 1.0, 0], [-1, 2.0, 0]]}
    d.update(change)
    return d


@pytest.mark.parametrize(
    ("forest", "named"),
    [
        (_leaf_forest(nodes=[[0, 0.0, 0], [-1, 1.0, 0], [-1, 2.0, 0]]), "rows after it"),
        (_leaf_forest(nodes=[[0, 0.0, 2], [-1, 1.0, 0], [-1, 2.0, 0]]), "within the nodes"),
        (_leaf_forest(nodes=[[5, 0.0, 1], [-1, 1.0, 0], [-1, 2.0, 0]]), "features must be"),
        (_leaf_forest(nodes=[[0, 0.5, 1.5], [-1, 1.0, 0], [-1, 2.0, 0]]), "whole numbers"),
        (_leaf_forest(nodes=[[0, np.nan, 1], [-1, 1.0, 0], [-1, 2.0, 0]]), "finite"),
        (_leaf_forest(roots=[3]), "roots must be rows"),
        (_leaf_forest(nodes=[1, 2, 3]), "shape"),
        ("a forest", "must be a table"),
        (_leaf_forest(nodes=[[0, 0.0, 10**400], [-1, 1.0, 0], [-1, 2.0, 0]]), "real numbers"),
        (_leaf_forest(nodes=[["0", "0.0", "1"], [-1, 1.0, 0], [-1, 2.0, 0]]), "real numbers"),
        (_leaf_forest(inputs=2.5), "forest inputs"),
        (_leaf_forest(depth=3), "no field 'depth'"),
        ({"inputs": 2, "roots": [0], "nodes": [[0, 0.0, i + 1] for i in range(300)]
          + [[-1, 0.0, 0]] * 2}, "at most 256 levels deep"),
    ],
)
def test_a_hostile_forest_is_refused_naming_what_is_wrong(forest, named):
    with pytest.raises(ValueError, match=named):
        policy_from_dict({"kind": "forest-greedy", "n_actions": 2, "forest": forest})


def test_a_plan_reply_with_two_policies_or_a_bad_forest_is_refused():
    pol = policy_from_dict({"kind": "forest-greedy", "n_actions": 2, "forest": _leaf_forest()})
    np.testing.assert_array_equal(pol.q_values(np.array([[-1.0], [1.0]])), [[1, 1], [2, 2]])
    msg = {"job": "j", "iterations": 1, "converged": True, **policy_fields(pol)}
    with pytest.raises(ProtocolError, match="one pair"):
        decode(_raw({**msg, "q": np.zeros((2, 4))}), "plan_reply")
    with pytest.raises(ProtocolError, match="3 columns"):
        decode(_raw({**msg, "nodes": np.zeros((3, 2))}), "plan_reply")
    hostile = {**msg, "nodes": np.array([[0, 0.0, 0], [-1, 1.0, 0], [-1, 2.0, 0]])}
    _, body = decode(_raw(hostile), "plan_reply")  # schema-valid: the policy refuses it
    with pytest.raises(ValueError, match="rows after it"):
        policy_of(body)


def test_fqi_settings_too_large_or_beside_another_planner_are_refused_by_name():
    with pytest.raises(ValueError, match=r"fqi trees 64 × up to 29999 nodes each"):
        FqiSettings(trees=64)
    with pytest.raises(ValueError, match="fqi samples"):
        FqiSettings(samples=0)
    with pytest.raises(ValueError, match=r"fqi settings \(trees 4\).*--planner lspi"):
        SolveSettings(fqi=FqiSettings(trees=4))
    with pytest.raises(ValueError, match=r"grid settings.*--planner fqi"):
        SolveSettings(planner="fqi", grid=GridSettings(cells=11))


def test_without_scikit_learn_fqi_is_refused_saying_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "sklearn", None)  # import sklearn now raises ImportError
    with pytest.raises(MissingDependency, match=r"pip install -e '\.\[fqi\]' in your abcrl"):
        require_sklearn()
    sim = envs.make("pendulum")
    with pytest.raises(MissingDependency):
        SolveSettings(planner="fqi").check_planning(sim)
    SolveSettings(planner="lspi").check_planning(sim)  # the others do not need it
    # A job for a running cluster's planners (run --connect) needs it there, not here.
    SolveSettings(planner="fqi").check_planning(sim, plans_here=False)


def test_a_forest_of_one_leaf_acts_and_values_every_state_alike():
    forest = Forest(3, np.array([0, 1]), np.array([[-1, 4.0, 0], [-1, 2.0, 0]]))
    pol = ForestGreedyPolicy(forest, 2)
    states = np.random.default_rng(0).normal(size=(7, 2))
    np.testing.assert_array_equal(pol.q_values(states), np.full((7, 2), 3.0))
    with pytest.raises(ValueError, match=r"states must be \(n, 2\)"):
        pol.q_values(np.zeros((5, 1)))


def _abcrl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*ABCRL, *args], capture_output=True, text=True, timeout=300)


def test_a_solved_forest_is_reported_logged_and_refused_when_too_big(tmp_path):
    out = tmp_path / "job"
    small = ["--env", "pendulum", "--ndat", "10", "--nsam", "60", "--nearest", "--accept", "3",
             "--nrol", "100", "--eval-episodes", "10", "--planner", "fqi",
             "--fqi-samples", "2000", "--fqi-trees", "4"]  # fmt: skip
    solved = _abcrl("solve", *small, "--out", str(out))
    assert solved.returncode == 0, solved.stderr
    report = _abcrl("report", str(out))
    assert report.returncode == 0, report.stderr
    assert (out / "policy.png").read_bytes()[:4] == b"\x89PNG"
    logged = _abcrl("data", "generate", "--env", "pendulum", "--ndat", "3", "--policy",
                    str(out / "policy.npz"), "--out", str(tmp_path / "log.jsonl"))  # fmt: skip
    assert logged.returncode == 0, logged.stderr
    assert _abcrl("data", "check", "--env", "pendulum", str(tmp_path / "log.jsonl")).returncode == 0
    # a log whose policies a job could not carry is refused when read, before any work
    big = {"kind": "grid-greedy", "grid": {"low": [-1, -1], "high": [1, 1], "cells": 600},
           "q": np.zeros((3, 360_000)).tolist()}  # fmt: skip
    episode = {"states": [[0.0, 0.0], [0.1, 0.0]], "actions": [0], "rewards": [1.0],
               "terminal": False, "policy": 0}  # fmt: skip
    path = tmp_path / "big.jsonl"
    path.write_text(json.dumps({"abcrl_history": 2, "policies": [big]}) + "\n"
                    + json.dumps(episode) + "\n")  # fmt: skip
    proc = _abcrl("data", "check", "--env", "pendulum", str(path))
    assert proc.returncode == 2 and "a job carries at most 1,000,000" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_an_online_loop_whose_forests_a_job_could_not_carry_is_refused_naming_what_fits():
    from abcrl.online_loop import OnlineLoop, OnlineSettings

    sim = envs.make("pendulum")
    with pytest.raises(ValueError, match=r"--rounds 10 .* --fqi-trees 4 --fqi-samples 6250\)"):
        OnlineLoop(sim, SolveSettings(planner="fqi", n_dat=5), OnlineSettings(10, 1))
    fits = FqiSettings(trees=4, samples=6250)  # what the line names: taken without a word
    OnlineLoop(sim, SolveSettings(planner="fqi", n_dat=5, fqi=fits), OnlineSettings(10, 1))
