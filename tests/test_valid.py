"""θ's valid set: declared conditions, checked on θ, on a prior's support and in the limits."""

import queue

import numpy as np
import pytest

from abcrl import envs
from abcrl.envs.valid import InvalidTheta, parse
from abcrl.priors import BoxUniform, IndependentPrior, ParamDistribution
from abcrl.tickets import check_model_work


def test_every_built_in_default_prior_lies_in_its_valid_set():
    for name in envs.names():
        sim = envs.make(name)
        sim.check_prior(sim.default_prior())
        sim.check_theta(sim.theta_star_array())


@pytest.mark.parametrize(
    ("theta", "says"),
    [
        ([-1.0, 0.5, 0.07, -0.07, 0.001, 0.0025, 0.2], "x_min < x_max"),
        ([0.5, -1.2, -0.07, 0.07, 0.001, 0.0025, 0.2], "v_min < v_max"),
        ([0.5, -1.2, 0.07, -0.07, 0.001, np.inf, 0.2], "finite"),
        ([0.5, -1.2, 0.07, -0.07, 0.001, 0.0025, np.nan], "finite"),
    ],
)
def test_a_mountain_car_theta_outside_the_valid_set_is_refused(theta, says):
    sim = envs.make("mountain-car")
    good = sim.theta_star_array()
    with pytest.raises(InvalidTheta, match=says):
        sim.check_theta(np.vstack([good, theta]))  # the bad row is found among good ones


def test_a_prior_is_refused_when_its_support_can_leave_the_valid_set():
    sim = envs.make("mountain-car")
    low, high = sim.default_prior().support()
    low[1], high[1] = -1.8, 0.3  # x_min can exceed x_max's 0.25
    with pytest.raises(InvalidTheta, match=r"x_min < x_max.*x_min ∈ \[-1.8, 0.3\]"):
        sim.check_prior(BoxUniform(low, high, sim.param_names))
    low, high = sim.default_prior().support()
    unbounded = [
        ParamDistribution(n, "uniform", {"loc": a, "scale": b - a})
        for n, a, b in zip(sim.param_names, low, high, strict=True)
    ]
    unbounded[1] = ParamDistribution("x_min", "norm", {"loc": -1.2, "scale": 0.1})
    with pytest.raises(InvalidTheta, match="x_min < x_max"):  # a normal reaches +∞
        sim.check_prior(IndependentPrior(unbounded))


def test_the_pendulums_substeps_count_in_the_work_limit():
    sim = envs.make("pendulum")
    prior = sim.default_prior()
    low, high = prior.support()
    assert sim.step_cost(low, high) == 20  # dt ≥ 0.005: 0.1/0.005 substeps
    check_model_work(sim, prior, 100, 459)
    low[5], high[5] = 2e-4, 3e-4  # valid, but 500 substeps a step
    with pytest.raises(ValueError, match="step cost"):
        check_model_work(sim, BoxUniform(low, high, sim.param_names), 100, 459)
    low[5] = 1e-9
    with pytest.raises(InvalidTheta, match="dt >= 1e-4"):
        check_model_work(sim, BoxUniform(low, high, sim.param_names), 1, 1)


@pytest.mark.parametrize("text", ["x_min <", "speed > 0", "x_min ~ x_max", "x_min < fast"])
def test_a_malformed_condition_names_the_simulator(text):
    with pytest.raises(ValueError, match="mountain-car: valid condition"):
        parse((text,), envs.MountainCar.param_names, "mountain-car")


def test_a_plan_in_an_invalid_model_is_refused_before_any_rollout():
    from abcrl.planning import plan

    sim = envs.make("mountain-car")
    theta = sim.theta_star_array()
    theta[0], theta[1] = theta[1], theta[0]  # x_max < x_min: an empty state box
    with pytest.raises(InvalidTheta, match="x_min < x_max"):
        plan(sim, theta, n_rol=10, horizon=10, seed=0)


def test_a_lease_of_a_job_that_is_gone_is_abandoned_between_passes_and_inside_them():
    from abcrl.sequential import SolveSettings, ticket_job
    from abcrl.services.sampler.passes import LeaseAbandoned, compute_in_passes
    from abcrl.tickets import compute_tickets

    sim = envs.make("mountain-car")
    job = ticket_job(sim, -50.0, SolveSettings(n_dat=5, statistic="utility", n_trj=20))
    whole = compute_tickets(job, 3, 11)
    for pass_seconds, passes in ((1e9, 5), (0.0, 8)):
        asked: list[int] = []
        parts = compute_in_passes(
            job, 3, 11, 40, lambda asked=asked: asked.append(1) or True, pass_seconds=pass_seconds
        )
        # One ticket first; then at most 2 (40 rows) or 1 (no time): asked between passes,
        # and with no time, inside them too (before each chunk of steps)
        assert len(asked) == passes - 1 if pass_seconds else len(asked) > passes - 1
        assert np.array_equal(parts.distance, whole.distance)  # nor do the pauses
    with pytest.raises(LeaseAbandoned):
        compute_in_passes(job, 3, 11, max_rows=40, keep_going=lambda: False)
    with pytest.raises(LeaseAbandoned, match="inside"):  # one pass, one ticket
        compute_in_passes(job, 3, 4, keep_going=lambda: False, pass_seconds=0.0)


def test_an_inbox_bounds_the_bytes_waiting_as_well_as_the_messages():
    """By count alone, 10⁴ messages of 16 MiB could wait (160 GiB); one sender's
    256 of them, 4 GiB."""
    import logging

    from abcrl.services.common import DropLog, Inbox

    drop = DropLog(logging.getLogger("test"))
    inbox = Inbox(drop, max_bytes=1000, per_sender_bytes=400)
    for i in range(10):
        inbox.put(i, sender="flood", size=100)
    assert drop.counts["overload"] == 6  # its own 400 bytes
    for i in range(10):
        inbox.put(i, sender=f"fake-{i}", size=300)
    assert drop.counts["overload"] == 6 + 8  # 1000 bytes in all
    inbox.put("result", sender="holder", trusted=True, size=300)  # a leaseholder's passes
    inbox.put("big", sender="holder", trusted=True, size=500)  # but not its own bound
    assert drop.counts["overload"] == 6 + 8 + 1
    for _ in range(4):
        inbox.get_nowait()  # the flood's four: their bytes are free again
    inbox.put("again", sender="flood", size=100)
    assert drop.counts["overload"] == 15


def test_a_planners_inbox_serves_its_clients_in_turn():
    """Plan requests were served in arrival order: one client's 64 queued plans of
    N_rol 10⁴ held the planner from every other client for minutes."""
    import logging

    from abcrl.services.common import DropLog, FairInbox
    from abcrl.services.planner.worker import _client

    drop = DropLog(logging.getLogger("test"))
    inbox = FairInbox(drop, per_sender=8)
    for i in range(10):
        inbox.put(f"a{i}", sender="flood")
    inbox.put("b0", sender="honest")
    inbox.put("c0", sender="other")
    assert drop.counts["overload"] == 2  # the flood's own bound
    got = [inbox.get(timeout=1) for _ in range(10)]
    assert got == ["a0", "b0", "c0", "a1", "a2", "a3", "a4", "a5", "a6", "a7"]
    with pytest.raises(queue.Empty):
        inbox.get(timeout=0.01)
    assert _client("abcrl/v1/planner/p-1/plan/c-1~job-1a2b") == "c-1"  # a coordinator's
    assert _client("abcrl/v1/planner/p-1/plan/job-1a2b") == "job-1a2b"  # no name: the job


def test_an_inbox_keeps_one_flooding_sender_from_crowding_out_the_others():
    import logging

    from abcrl.services.common import DropLog, Inbox

    drop = DropLog(logging.getLogger("test"))
    inbox = Inbox(drop, maxsize=10, per_sender=4)
    for i in range(50):
        inbox.put(i, sender="flood")
    assert drop.counts["overload"] == 46  # its own bound, long before the total one
    for i in range(20):
        inbox.put(i, sender=f"fake-{i}")
    inbox.put("result", sender="holder", trusted=True)  # a leaseholder's result passes
    got = []
    while True:
        try:
            got.append(inbox.get_nowait())
        except queue.Empty:
            break
    assert got.count("result") == 1 and len(got) == 4 + 6 + 1
