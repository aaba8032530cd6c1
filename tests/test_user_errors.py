"""A user's code failing where the checks before a job never looked, said in one line.

Found by a new user's trial: a policy returning action 7 ran to an answer, a
policy's error was blamed on the simulator, a simulator failing only in the
planner's rollouts or at θ* gave a traceback (or NaN values, not even JSON), and
on a cluster the job waited out its whole timeout for another planner.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import LOG
from plugins.broken import RareNan, RareRaise
from plugins.drift import PushFails, PushOutside

from abcrl import envs
from abcrl.envs import Pendulum
from abcrl.planning import evaluate_all, plan_model
from abcrl.policies import RandomPolicy
from abcrl.sequential import SolveSettings, observe
from abcrl.services.coordinator.api import solve_on_cluster
from abcrl.services.coordinator.errors import JobRefused
from abcrl.services.planner.worker import Planner
from abcrl.services.sampler.worker import Sampler
from abcrl.user_errors import PolicyError, SimulatorError

ABCRL = [sys.executable, "-m", "abcrl"]
BAND = 2.63  # m inside RareNan's and RareRaise's band


def test_a_users_policy_that_raises_or_acts_outside_the_actions_is_named():
    states, u = np.zeros((4, 1)), np.full((4, 1), 0.1)
    with pytest.raises(PolicyError, match=r"plugins\.drift:PushOutside\.act returned action 7; "
                                          r"allowed 0 … 2"):  # fmt: skip
        PushOutside(1.0).act(states, u)
    failed = r"policy plugins\.drift:PushFails raised RuntimeError: controller offline \(at "
    with pytest.raises(PolicyError, match=failed + r".*drift\.py:\d+\)"):
        PushFails(1.0).act(states, u)


def test_data_generate_with_a_bad_policy_says_so_and_writes_nothing(tmp_path):
    policy = tmp_path / "p.json"
    policy.write_text(json.dumps({"kind": "plugins.drift:PushOutside", "params": {"p": 0.5}}))
    out = tmp_path / "log.jsonl"
    env = {"PYTHONPATH": str(Path(__file__).resolve().parent), "PATH": ""}
    proc = subprocess.run([*ABCRL, "data", "generate", "--env", "plugins.drift:DriftWalk",
                           "--ndat", "5", "--policy", str(policy), "--out", str(out)],
                          capture_output=True, text=True, timeout=60, env=env)  # fmt: skip
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "drawing 5 episodes at θ* failed: policy plugins.drift:PushOutside.act returned " \
           "action 7" in proc.stderr and not out.exists()  # fmt: skip


def test_a_simulator_failing_in_the_planners_rollouts_or_at_theta_star_is_one_line():
    theta = np.array([BAND, *Pendulum.theta_star[1:]])
    with pytest.raises(SimulatorError, match=r"planner's rollouts in the accepted model failed: "
                                             r"rare-raise raised RuntimeError"):  # fmt: skip
        plan_model(RareRaise(), theta, planner="lspi", n_rol=20, horizon=30, seed=0)
    with pytest.raises(SimulatorError, match=r"rare-nan\.step gave a non-finite reward or state "
                                             r"in the planner's rollouts"):  # fmt: skip
        plan_model(RareNan(), theta, planner="lspi", n_rol=20, horizon=30, seed=0)

    class NanAtStar(RareNan):
        theta_star = (BAND, *Pendulum.theta_star[1:])

    sim = NanAtStar()
    policy = RandomPolicy(sim.n_actions)
    with pytest.raises(SimulatorError, match=r"evaluating the policies at θ\* \(5 episodes\) "
                                             r"gave the values \[nan\]"):  # fmt: skip
        evaluate_all(sim, [policy], episodes=5, horizon=30, gamma=0.99, seed=0)
    # and the episodes solve draws at θ* itself (a traceback, "the observed mean utility
    # must be finite", until a helper's trial found it)
    drawn = r"drawing 5 episodes at θ\*: rare-nan\.step gave a non-finite reward or state"
    with pytest.raises(SimulatorError, match=drawn + " in episode 0"):
        observe(sim, 5, 0, horizon=30, gamma=0.99)


def test_a_pause_that_leaves_the_work_is_not_blamed_on_the_simulator():
    """A planner's or sampler's pausing hook raises to leave a simulation: that is no
    error of the simulator's code, and must reach the worker as it was raised."""
    from abcrl.lspi import PlanCancelled
    from abcrl.rollout import pausing

    def leave() -> None:
        raise PlanCancelled("nobody waits")

    with pausing(leave), pytest.raises(PlanCancelled, match="nobody waits"):
        plan_model(envs.make("pendulum"), np.array(Pendulum.theta_star), planner="lspi",
                   n_rol=20, horizon=30, seed=0)  # fmt: skip


def test_a_planner_the_simulator_fails_in_refuses_at_once(inprocess, monkeypatch):
    """Every planner would fail alike: the job ends then, not after its timeout."""
    import abcrl.services.planner.worker as worker

    def fails(*args, **kwargs):
        raise SimulatorError("the planner's rollouts in the accepted model failed: x raised Y")

    monkeypatch.setattr(worker, "plan_model", fails)
    start, coordinator = inprocess
    start(Sampler, "s-1")
    start(Planner, "p-1")
    settings = SolveSettings(n_dat=5, n_rol=50, eval_episodes=10, statistic="utility")
    said = r"every planner refused job .*: p-1: the planner's rollouts in the accepted model"
    with pytest.raises(JobRefused, match=said) as refused:
        solve_on_cluster(coordinator(), envs.make("pendulum"), settings, LOG, timeout=120)
    assert refused.value.job_fault  # the job's own simulator: run exits 2, as solve does
