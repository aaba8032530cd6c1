"""The services as objects in one process: a router session, a sampler and a planner on
threads, and the coordinator's API on the test's thread, all on loopback.

The same code as the processes of tests/test_cluster.py, without their start-up
cost, and with the workers' state at hand to look at.
"""

from __future__ import annotations

import pytest
from conftest import LOG

from abcrl import envs
from abcrl.sequential import SolveSettings, solve
from abcrl.services.coordinator.api import solve_on_cluster, submit
from abcrl.services.coordinator.errors import JobRefused
from abcrl.services.planner.worker import Planner
from abcrl.services.sampler.worker import Sampler


def test_a_sampler_and_a_planner_on_threads_answer_as_solve(inprocess):
    start, coordinator = inprocess
    start(Sampler, "s-1")
    start(Planner, "p-1")
    sim = envs.make("mountain-car")
    settings = SolveSettings(n_dat=5, n_rol=200, eval_episodes=20, statistic="utility", seed=3)
    result = solve_on_cluster(coordinator(), sim, settings, LOG, timeout=60)
    alone = solve(sim, settings)
    for key in ("accepted", "epsilon", "rounds", "policy", "values", "posterior", "diagnostics"):
        assert result[key] == alone[key], key
    assert result["workers"]["s-1"]["tickets"] == result["tickets_simulated"] > 0


def test_a_sampler_that_does_not_allow_the_simulator_refuses_and_the_job_says_why(inprocess):
    start, coordinator = inprocess
    sampler = start(Sampler, "s-strict")
    start(Planner, "p-1", envs.Allow(("plugins",)))
    sim = envs.make("plugins.drift:DriftWalk", envs.Allow(("plugins",)))
    settings = SolveSettings(n_dat=5, n_rol=50, eval_episodes=10, statistic="utility")
    with pytest.raises(JobRefused, match=r"every sampler refused job .*is not allowed here"):
        solve_on_cluster(coordinator(), sim, settings, LOG, timeout=30)
    assert all(state.refused for state in sampler.jobs.values())


def test_two_jobs_submitted_on_one_session_each_get_their_own_answer(inprocess):
    start, coordinator = inprocess
    start(Sampler, "s-1")
    start(Sampler, "s-2")
    start(Planner, "p-1")
    session = coordinator()
    runs = {}
    for name, seed in (("pendulum", 5), ("mountain-car", 6)):
        settings = SolveSettings(
            n_dat=5, n_rol=200, eval_episodes=20, statistic="utility", seed=seed
        )
        sim = envs.make(name)
        runs[name] = (sim, settings, submit(session, sim, settings, LOG, timeout=60))
    for sim, settings, future in runs.values():
        result, alone = future.result(timeout=300), solve(sim, settings)
        assert result["env"] == sim.name
        for key in ("accepted", "epsilon", "policy", "values", "diagnostics"):
            assert result[key] == alone[key], (sim.name, key)


def test_a_planner_token_whose_name_is_no_key_chunk_is_no_member(inprocess):
    """Found by an attack: a token alive/planner/!evil sorted first among the planners,
    and making its plan request's key raised ValueError in every job's planning step."""
    start, coordinator = inprocess
    start(Sampler, "s-1")
    start(Planner, "p-1")
    evil = coordinator()
    token = evil.liveliness().declare_token("abcrl/v1/alive/planner/!evil")
    sim = envs.make("pendulum")
    settings = SolveSettings(n_dat=5, n_rol=50, eval_episodes=10, statistic="utility", seed=2)
    result = solve_on_cluster(coordinator(), sim, settings, LOG, timeout=60)
    token.undeclare()
    assert result["policy"] == solve(sim, settings)["policy"]
