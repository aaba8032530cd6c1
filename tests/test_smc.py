"""ABC-SMC: its proposal, its tickets' independence of blocks, its generations and stops."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest
from toy import BernoulliBandit

from abcrl.policies import RandomPolicy
from abcrl.priors import BoxUniform
from abcrl.proposal import Proposal
from abcrl.seeding import Purpose, stream
from abcrl.sequential import SolveSettings
from abcrl.smc import (
    RESAMPLE_BELOW,
    SmcSettings,
    abc_smc,
    effective_size,
    resampled,
    weighted_order,
    weights_of,
)
from abcrl.statistics import UtilityStatistic
from abcrl.tickets import LoggedPolicy, TicketJob, compute_tickets


def bandit_job(seed: int = 0) -> TicketJob:
    sim = BernoulliBandit()
    return TicketJob(
        simulator=sim, prior=sim.default_prior(),
        logged=(LoggedPolicy(RandomPolicy(1), 200, 0.31, 50),),  # never hit exactly
        statistic=UtilityStatistic("utility", 0.5, 1.0), n_trj=50, horizon=1, gamma=0.99,
        seed=seed,
    )  # fmt: skip


@pytest.mark.parametrize(
    ("make", "named"),
    [
        (lambda: Proposal(1, np.zeros((3, 2)), np.ones(2), np.eye(2)[None]), "one weight each"),
        (lambda: Proposal(1, np.zeros((3, 2)), -np.ones(3), np.eye(2)[None]), "≥ 0"),
        (lambda: Proposal(1, np.zeros((3, 2)), np.ones(3), np.ones((1, 2, 2))), "lower triangular"),
        (lambda: Proposal(0, np.zeros((3, 2)), np.ones(3), np.eye(2)[None]), "generation"),
        (lambda: Proposal(1, np.full((3, 2), np.nan), np.ones(3), np.eye(2)[None]), "finite"),
    ],
)
def test_a_malformed_proposal_is_refused_by_name(make, named):
    with pytest.raises(ValueError, match=named):
        make()


def test_proposals_stay_in_the_priors_support_and_weights_undo_the_kernel():
    prior = BoxUniform(np.zeros(2), np.ones(2), ("a", "b"))
    pop = np.array([[0.01, 0.5], [0.99, 0.5], [0.5, 0.02]])
    prop = Proposal.of(1, pop, np.full(3, 1 / 3))
    rng = stream(0, 0, 1)
    draws = np.array([prop.draw(rng, prior) for _ in range(300)])
    assert np.all((draws >= 0) & (draws <= 1))
    w = weights_of(prior, prop, draws)
    assert w.shape == (300,) and abs(w.sum() - 1) < 1e-12 and np.all(w > 0)
    # Where proposals are dense (near the ancestors) the weights are low, and the reverse.
    near = np.min(np.linalg.norm(draws[:, None] - pop[None], axis=2), axis=1)
    assert np.corrcoef(near, w)[0, 1] > 0


def test_a_generations_tickets_do_not_depend_on_how_they_are_split():
    job = bandit_job()
    prop = Proposal.of(1, np.array([[0.2], [0.3], [0.4]]), np.ones(3))
    g = replace(job, proposal=prop)
    whole = compute_tickets(g, 0, 10)
    parts = [compute_tickets(g, 0, 3), compute_tickets(g, 3, 10)]
    assert whole.theta.tobytes() == np.vstack([p.theta for p in parts]).tobytes()
    assert whole.distance.tobytes() == np.concatenate([p.distance for p in parts]).tobytes()
    prior_tickets = compute_tickets(job, 0, 10)  # generation 0's: the rejection sampler's
    assert not np.array_equal(prior_tickets.theta, whole.theta)


def test_smc_narrows_epsilon_each_generation_and_concentrates_on_the_truth():
    res = abc_smc(bandit_job(), SmcSettings(population=100, generations=5))
    eps = [g["epsilon"] for g in res.generations]
    assert len(eps) >= 3 and all(a > b for a, b in itertools.pairwise(eps))
    theta = res.accepted.posterior.theta[:, 0]
    mean = float(np.sum(res.weights * theta))
    sd = float(np.sqrt(np.sum(res.weights * (theta - mean) ** 2)))
    assert abs(mean - 0.3) < 0.05 and sd < 0.1  # prior U(0, 1): sd 0.29
    needed = [g["needed"] for g in res.generations]
    assert needed == sorted(needed) and res.accepted.rounds == len(eps)


def test_the_model_planned_in_is_a_draw_by_weight_not_the_lowest_ticket():
    res = abc_smc(bandit_job(), SmcSettings(population=60, generations=3))
    post = res.accepted.posterior
    assert res.accepted.ticket == post.ticket[0] and res.accepted.theta == post.theta[0]
    assert sorted(post.ticket) == sorted(set(post.ticket.tolist()))  # a reordering, no repeats
    again = abc_smc(bandit_job(), SmcSettings(population=60, generations=3))
    assert again.accepted.posterior.ticket.tolist() == post.ticket.tolist()  # seeded
    np.testing.assert_allclose(res.weights.sum(), 1.0)
    # the order draws by weight: a model of weight 0.9 comes first nine times in ten
    w = np.array([0.05, 0.05, 0.9])
    firsts = [int(weighted_order(w, stream(s, Purpose.PLAN, 6))[0]) for s in range(400)]
    assert 0.85 < firsts.count(2) / 400 < 0.95


def test_degenerate_weights_are_resampled_before_the_next_generation_proposes():
    theta = np.arange(10.0)[:, None]
    distance = np.arange(10.0) / 10
    even = np.full(10, 0.1)
    same = resampled(theta, even, distance, stream(0, Purpose.SMC, 1))
    assert same[0] is theta and same[1] is even  # effective size 10: kept as it is
    heavy = np.array([0.91] + [0.01] * 9)
    assert effective_size(heavy) < RESAMPLE_BELOW * 10
    t, w, d = resampled(theta, heavy, distance, stream(0, Purpose.SMC, 1))
    np.testing.assert_array_equal(w, np.full(10, 0.1))
    assert (t[:, 0] == 0).sum() >= 6 and np.array_equal(d, t[:, 0] / 10)  # rows kept whole
    again = resampled(theta, heavy, distance, stream(0, Purpose.SMC, 1))
    np.testing.assert_array_equal(again[0], t)  # its stream alone decides


def test_smc_stops_on_its_budget_and_on_its_epsilon_target():
    job = bandit_job()
    budget = abc_smc(job, SmcSettings(population=50, generations=20, budget=400))
    assert budget.generations[-1]["needed"] <= 400 + 100  # may finish the generation begun
    assert len(budget.generations) < 20
    target = abc_smc(job, SmcSettings(population=50, generations=20, epsilon=0.05))
    assert target.accepted.epsilon <= 0.05 or len(target.generations) == 20
    assert target.generations[-2]["epsilon"] > 0.05


def test_settings_refuse_smc_knobs_without_smc_and_k_beyond_the_population():
    with pytest.raises(ValueError, match="ABC-SMC's: with --sampler rejection"):
        SolveSettings(smc=SmcSettings(population=50))
    with pytest.raises(ValueError, match="smc population = 50"):
        SolveSettings(sampler="smc", smc=SmcSettings(population=50), plan_models=60)
    with pytest.raises(ValueError, match=r"abc settings \(accept 60\) are the rejection"):
        SolveSettings(sampler="smc", abc=replace(SolveSettings().abc, accept=60))
    with pytest.raises(ValueError, match="smc population"):
        SmcSettings(population=0)
    with pytest.raises(ValueError, match="ABC-SMC with the hoeffding statistic"):
        SolveSettings(sampler="smc", statistic="hoeffding")


def test_the_local_kernel_gives_each_ancestor_its_neighbours_spread():
    theta = np.array([[0.0, 0.0], [0.1, 0.0], [1.0, 1.0], [1.0, 1.1]])
    dist = np.array([0.1, 0.2, 5.0, 5.0])  # only the first two lie within ε = 1
    local = Proposal.of(1, theta, np.ones(4), distance=dist, epsilon=1.0)
    wide = Proposal.of(1, theta, np.ones(4))
    assert local.chol.shape == (4, 2, 2) and wide.chol.shape == (1, 2, 2)
    cov = local.chol @ np.transpose(local.chol, (0, 2, 1))
    # Ancestor 0's neighbours are itself and (0.1, 0): spread along the first axis only.
    np.testing.assert_allclose(cov[0], [[0.005, 0.0], [0.0, 0.0]], atol=1e-5)  # + the floor
    assert cov[2][0, 0] > 0.5  # a far ancestor is sent back towards the near ones
    assert np.all(np.isfinite(local.log_mixture(theta)))


def test_a_population_of_fewer_models_than_parameters_still_gets_kernels():
    """Mountain car has 7 parameters; 5 models within ε gave singular covariances."""
    theta = np.random.default_rng(0).uniform(0.4, 0.6, (5, 7))
    dist = np.array([0.1, 0.2, 0.3, 5.0, 5.0])
    prop = Proposal.of(1, theta, np.ones(5), distance=dist, epsilon=1.0)
    assert np.all(np.isfinite(prop.chol)) and np.all(np.diagonal(prop.chol, axis1=1, axis2=2) > 0)
    same = Proposal.of(1, np.ones((3, 7)), np.ones(3))  # no spread at all: the floor
    assert np.all(np.diagonal(same.chol, axis1=1, axis2=2) > 0)


def test_a_proposal_outside_the_priors_support_is_refused_with_the_job():
    job = bandit_job()
    with pytest.raises(ValueError, match=r"outside the prior's support"):
        replace(job, proposal=Proposal.of(1, np.array([[0.5], [1.7]]), np.ones(2)))


def test_a_weighted_sample_counts_as_its_effective_size_in_the_diagnostics():
    from abcrl.diagnostics import _parameters
    from abcrl.rejection import AbcResult
    from abcrl.tickets import TicketResults

    theta = np.random.default_rng(1).uniform(0, 1, (50, 1))
    post = TicketResults(np.arange(50), theta, np.zeros(50), np.zeros(50))
    acc = AbcResult(0, theta[0], 0.0, 0.0, 1.0, 1, 50, post)
    prior = BoxUniform(np.zeros(1), np.ones(1), ("p",))
    heavy = np.full(50, 1e-6)
    heavy[0] = 1.0
    heavy /= heavy.sum()
    assert _parameters(acc, prior, ("p",), heavy)["p"]["verdict"] == "too few accepted"
    even = np.full(50, 1 / 50)
    assert _parameters(acc, prior, ("p",), even)["p"]["verdict"] == "not identified"


def test_an_online_rounds_record_carries_its_smc_generations_and_work():
    import warnings

    import abcrl

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # diagnostics on a tiny job
        loop = abcrl.online("pendulum", rounds=1, episodes=5, n_dat=10, seed=3, sampler="smc",
                            smc_population=20, smc_generations=2, n_rol=100,
                            eval_episodes=20)  # fmt: skip
        record = loop.step()
    generations = record["smc"]["generations"]
    assert len(generations) == 2 and all(g["accepted"] == 20 for g in generations)
    assert record["tickets_simulated"] >= 2 * 20


def test_generations_stop_their_tickets_early_with_the_same_answer():
    """ε_g is known before generation g draws, and a generation keeps only its accepted
    tickets' distances (never stopped): stopping the others early changes nothing."""
    from abcrl import envs
    from abcrl.sequential import observe, ticket_job

    sim = envs.make("mountain-car")
    st = SolveSettings(n_dat=10, seed=1, statistic="utility", n_trj=20)
    job = ticket_job(sim, observe(sim, 10, 1, horizon=st.horizon, gamma=st.gamma), st)
    assert job.early_rejection is not None  # the default, as the job gives it
    settings = SmcSettings(population=20, generations=3)
    on, off = abc_smc(job, settings), abc_smc(replace(job, early_rejection=None), settings)
    assert np.array_equal(on.accepted.posterior.theta, off.accepted.posterior.theta)
    assert np.array_equal(on.weights, off.weights) and on.generations == off.generations
    assert on.accepted.tickets_simulated == off.accepted.tickets_simulated
    last = on.accepted.tickets
    assert not last.complete.all() and off.accepted.tickets.complete.all()
    stopped = ~last.complete  # proven rejected: at or above the generation's ε
    assert np.all(last.distance[stopped] >= on.accepted.epsilon)


def test_no_early_rejection_is_an_smc_setting_now():
    from abcrl.rejection import AbcSettings

    SolveSettings(sampler="smc", abc=AbcSettings(early_rejection=False))  # not refused
    with pytest.raises(ValueError, match="rejection sampler's"):
        SolveSettings(sampler="smc", abc=AbcSettings(n_sam=500))


def test_the_smc_kernel_is_a_flag_and_a_keyword_as_it_is_a_job_file_field():
    """[smc] kernel existed in job files alone (no --smc-kernel, no smc_kernel keyword)."""
    import argparse

    from abcrl.api.jobs import make_job
    from abcrl.cli import build_parser
    from abcrl.cli.jobs import overrides

    args = build_parser().parse_args(["solve", "--env", "pendulum", "--smc-kernel", "global"])
    assert isinstance(args, argparse.Namespace)
    assert overrides(args)["smc.kernel"] == "global"
    job = make_job("pendulum", {"n_dat": 5, "sampler": "smc", "smc_kernel": "global"})
    assert job.settings.smc.kernel == "global"
