"""The services as objects in one process: a router session, a sampler and a planner on
threads, and the coordinator's API on the test's thread, all on loopback.

The same code as the processes of tests/test_cluster.py, without their start-up
cost, and with the workers' state at hand to look at.
"""

from __future__ import annotations

import time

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
    with pytest.raises(JobRefused, match=r"every sampler refused job .*is not allowed here") as no:
        solve_on_cluster(coordinator(), sim, settings, LOG, timeout=30)
    assert all(state.refused for state in sampler.jobs.values())
    assert not no.value.job_fault  # this cluster's rule, not the job's code: run exits 1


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


def test_jobs_that_only_say_wait_take_no_time_from_a_real_one(inprocess):
    """Found by an attack: 20 announced jobs whose leases always answered "wait" were each
    waited for in turn, credited the wait as their share: a real job crawled."""
    from abcrl.net import keys
    from abcrl.net.jobspec import job_to_wire
    from abcrl.net.messages import encode
    from abcrl.sequential import ticket_job

    start, coordinator = inprocess
    sampler = start(Sampler, "s-1")
    start(Planner, "p-1")
    sim = envs.make("pendulum")
    fake = coordinator()
    decls = []
    for i in range(5):
        job_id = f"job-waitwaitwai{i}"
        spec = encode("job_spec", job_to_wire(job_id, ticket_job(sim, 50.0, SolveSettings(
            n_dat=5, statistic="utility"))))  # fmt: skip
        wait = encode("lease", {"job": job_id, "status": "wait", "lease": 0, "k0": 0, "k1": 0})
        decls += [
            fake.liveliness().declare_token(keys.alive("job", job_id)),
            fake.declare_queryable(keys.spec(job_id), lambda q, b=spec: q.reply(q.key_expr, b)),
            fake.declare_queryable(keys.lease(job_id), lambda q, b=wait: q.reply(q.key_expr, b)),
        ]
    real = envs.make("mountain-car")  # a job of a few seconds of tickets, two ε rounds
    settings = SolveSettings(n_dat=10, n_rol=50, eval_episodes=10, statistic="utility", seed=4)
    result = solve_on_cluster(coordinator(), real, settings, LOG, timeout=120)
    waited = sum(st.used for j, st in sampler.jobs.items() if j.startswith("job-waitwait"))
    for d in decls:
        d.undeclare()
    assert result["policy"] == solve(real, settings)["policy"]
    # Before: waited for whenever it had used less, with no query out (0.8 s in all).
    assert waited < 0.25, waited


def test_a_cancel_from_anyone_but_the_jobs_coordinator_stops_no_plan(inprocess):
    """Found by an attack: cancels put for every job seen made planning fail."""
    import threading

    from abcrl.net import keys
    from abcrl.net.messages import encode

    start, coordinator = inprocess
    start(Sampler, "s-1")
    start(Planner, "p-1")
    forger, stop, jobs = coordinator(), threading.Event(), []

    def spam() -> None:  # the job's cancel key, from its start to its end, a wrong nonce
        while not stop.is_set():
            for job in jobs:
                forger.put(keys.cancel("p-1", job), encode("cancel", {"job": job,
                                                                        "nonce": "0" * 32}))
            time.sleep(0.005)

    sim = envs.make("pendulum")
    settings = SolveSettings(n_dat=5, n_rol=300, eval_episodes=10, statistic="utility", seed=6)
    thread = threading.Thread(target=spam, daemon=True)
    thread.start()
    try:
        result = solve_on_cluster(coordinator(), sim, settings, LOG, timeout=60,
                                  on_start=jobs.append)  # fmt: skip
    finally:
        stop.set()
        thread.join(timeout=10)
    assert result["policy"] == solve(sim, settings)["policy"]


def test_a_job_that_does_not_fit_the_wire_is_refused_before_any_work(inprocess):
    """A simulator named past the spec's 128 characters gave the encoder's traceback."""
    from plugins.drift import DriftWalk

    from abcrl.services.coordinator.errors import JobUnsendable

    long = type("Walk" + "k" * 130, (DriftWalk,), {"__module__": "plugins.drift"})
    _, coordinator = inprocess
    settings = SolveSettings(n_dat=5, n_rol=50, eval_episodes=10, statistic="utility")
    with pytest.raises(JobUnsendable, match=r"the job cannot be sent to workers: job_spec\.sim"):
        solve_on_cluster(coordinator(), long(), settings, LOG, timeout=30)
