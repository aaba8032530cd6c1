import numpy as np
import pytest

from abcrl import envs
from abcrl.policies import RandomPolicy
from abcrl.rollout import horizon_for, utility_range
from abcrl.seeding import Purpose, stream
from abcrl.statistics import UtilityStatistic
from abcrl.tickets import LoggedPolicy, TicketJob, TicketResults, compute_tickets


def make_job(name, seed=11, n_trj=100, statistic="hoeffding", data_utility=None):
    sim = envs.make(name)
    h = horizon_for(0.99)
    return TicketJob(
        simulator=sim,
        prior=sim.default_prior(),
        logged=(
            LoggedPolicy(
                RandomPolicy(3),
                100,
                (7.5 if name == "pendulum" else -80.0) if data_utility is None else data_utility,
                n_trj,
            ),
        ),
        statistic=UtilityStatistic(statistic, 0.5, utility_range(sim.reward_range, 0.99, h)),
        n_trj=n_trj,
        horizon=h,
        gamma=0.99,
        seed=seed,
    )


@pytest.mark.parametrize("name", ["mountain-car", "pendulum"])
def test_results_do_not_depend_on_the_split_into_blocks(name):
    job = make_job(name)
    whole = compute_tickets(job, 0, 100)
    split = TicketResults.concat([compute_tickets(job, 0, 37), compute_tickets(job, 37, 100)])
    for field in ("ticket", "theta", "utility", "distance"):
        assert np.array_equal(getattr(whole, field), getattr(split, field)), field
    single = compute_tickets(job, 63, 64)
    assert np.array_equal(single.distance, whole.distance[63:64])
    assert len(np.unique(whole.utility)) == 100


def test_theta_k_comes_from_stream_seed_k():
    job = make_job("pendulum")
    res = compute_tickets(job, 5, 9)
    for i, k in enumerate(range(5, 9)):
        expected = job.prior.sample(stream(job.seed, Purpose.TICKET, k), 1)[0]
        assert np.array_equal(res.theta[i], expected)


def test_another_seed_gives_other_tickets():
    a = compute_tickets(make_job("pendulum", seed=1), 0, 10)
    b = compute_tickets(make_job("pendulum", seed=2), 0, 10)
    assert not np.any(a.theta == b.theta)


def test_distance_is_the_statistic_of_the_simulated_mean():
    job = make_job("pendulum", statistic="utility", data_utility=7.0)
    res = compute_tickets(job, 0, 20)
    np.testing.assert_array_equal(res.distance, np.abs(7.0 - res.utility))
    hoeff = compute_tickets(make_job("pendulum", data_utility=7.0), 0, 20)
    np.testing.assert_allclose(
        hoeff.distance,
        res.distance
        - job.statistic.__class__("hoeffding", 0.5, job.statistic.u_range).bound(100, 100),
    )


def test_bad_ranges_and_jobs():
    job = make_job("pendulum")
    with pytest.raises(ValueError, match="k0 < k1"):
        compute_tickets(job, 5, 5)
    with pytest.raises(ValueError, match="the prior has 7 parameters, pendulum needs 6"):
        TicketJob(
            simulator=envs.make("pendulum"),
            prior=envs.make("mountain-car").default_prior(),
            logged=(LoggedPolicy(RandomPolicy(3), 100, 1.0, 5),),
            statistic=job.statistic,
            n_trj=5,
            horizon=5,
            gamma=0.99,
            seed=0,
        )


def test_solve_settings_refuse_bad_values_before_any_work():
    from abcrl.lspi import LspiSettings
    from abcrl.sequential import SolveSettings, ticket_job

    with pytest.raises(ValueError, match=r"lspi.gamma \(0.99\) must equal gamma \(0.95\)"):
        SolveSettings(gamma=0.95)
    allowed = "'hoeffding' or 'utility' or 'features' or 'ends'"
    with pytest.raises(ValueError, match=f"statistic must be {allowed}, got 'ks'"):
        SolveSettings(statistic="ks")
    with pytest.raises(ValueError, match=r"delta must be a finite number in \(0, 1\)"):
        SolveSettings(delta=2.0, statistic="utility")
    ok = SolveSettings(gamma=0.95, lspi=LspiSettings(gamma=0.95))
    assert ok.horizon == 90  # 0.95^90 ≤ 0.01 < 0.95^89
    geometric = SolveSettings(geometric=True, statistic="hoeffding")
    geo = ticket_job(envs.make("pendulum"), 7.0, geometric)
    assert geo.statistic.u_range == 459.0  # undiscounted sums of up to H rewards


def test_pendulum_refuses_non_positive_dt():
    sim = envs.make("pendulum")
    with pytest.raises(ValueError, match=r"dt must be > 0; row 1 has dt = 0.0"):
        sim.substeps(np.array([0.01, 0.0]))


def early_job(name, epsilon0=0.5, n_sam=40, **kw):
    from dataclasses import replace

    from abcrl.tickets import EarlyRejection

    return replace(
        make_job(name, statistic="utility", **kw), early_rejection=EarlyRejection(epsilon0, n_sam)
    )


@pytest.mark.parametrize(
    ("name", "geometric"), [("mountain-car", False), ("pendulum", False), ("pendulum", True)]
)
def test_early_rejection_only_stops_tickets_it_can_prove_rejected(name, geometric):
    from dataclasses import replace

    exact_job = replace(make_job(name, statistic="utility"), geometric=geometric)
    early = replace(early_job(name), geometric=geometric)
    exact, cut = compute_tickets(exact_job, 0, 120), compute_tickets(early, 0, 120)
    eps = early.early_rejection.threshold(exact.ticket)
    assert np.array_equal(eps[[0, 39, 40, 80]], [0.5, 0.5, 1.0, 2.0])  # ε doubles per round
    done = cut.complete
    # finished tickets are bit-identical to the exact ones, stopped ones provably rejected
    assert np.array_equal(cut.distance[done], exact.distance[done])
    assert np.array_equal(cut.theta, exact.theta)
    assert np.all(exact.distance[~done] >= eps[~done])
    assert np.all(cut.distance[~done] >= eps[~done])
    assert np.all(cut.distance[~done] <= exact.distance[~done] + 1e-9)
    assert np.array_equal(exact.distance < eps, cut.distance < eps)  # the same verdicts
    if name == "mountain-car":
        assert (~done).sum() > 60  # most mountain-car tickets are far from Û_dat


def test_early_rejection_does_not_depend_on_the_split_into_blocks():
    job = early_job("mountain-car")
    whole = compute_tickets(job, 0, 100)
    split = TicketResults.concat([compute_tickets(job, 0, 37), compute_tickets(job, 37, 100)])
    assert not whole.complete.all()
    for field in ("ticket", "theta", "utility", "distance", "complete"):
        assert np.array_equal(getattr(whole, field), getattr(split, field)), field
