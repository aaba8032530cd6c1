from dataclasses import replace

import numpy as np
import pytest
import scipy.stats
from toy import BernoulliBandit

from abcrl.policies import RandomPolicy
from abcrl.rejection import AbcSettings, NoModelAccepted, abc_rl, abc_rl_sample, round_range
from abcrl.statistics import UtilityStatistic
from abcrl.tickets import EarlyRejection, LoggedPolicy, TicketJob, compute_tickets


def bandit_job(data_utility, n_trj, low=0.0, high=1.0, seed=2013):
    sim = BernoulliBandit(low, high)
    return TicketJob(
        simulator=sim,
        prior=sim.default_prior(),
        logged=(LoggedPolicy(RandomPolicy(1), 1, data_utility, n_trj),),
        statistic=UtilityStatistic("utility", 0.5, 1.0),
        n_trj=n_trj,
        horizon=1,
        gamma=0.99,
        seed=seed,
    )


def mixture_cdf(js, n):
    def cdf(p):
        return np.mean([scipy.stats.beta(j + 1, n - j + 1).cdf(p) for j in js], axis=0)

    return cdf


def test_accepted_samples_follow_the_exact_abc_posterior():
    """Uniform prior, Binomial data: the ABC posterior is a Beta mixture over accepted counts."""
    n, u_dat, eps = 20, 0.3, 0.151
    job = bandit_job(u_dat, n)
    accepted, simulated = abc_rl_sample(job, eps, 0, 20000, block=2000, first_only=False)
    assert simulated == 20000
    js = [j for j in range(n + 1) if abs(j / n - u_dat) < eps]
    assert js == [3, 4, 5, 6, 7, 8, 9]
    # Each count j has prior-predictive probability 1/(n+1): acceptance rate 7/21.
    rate = scipy.stats.binomtest(len(accepted), 20000, 7 / 21)
    assert rate.pvalue > 0.01
    p = accepted.theta[:, 0]
    assert scipy.stats.kstest(p, mixture_cdf(js, n)).pvalue > 0.01
    # The test has power: the exact posterior (j = 6 only, no tolerance) is rejected.
    assert scipy.stats.kstest(p, mixture_cdf([6], n)).pvalue < 1e-6
    assert np.all(np.abs(accepted.utility - u_dat) < eps)


def test_abc_rl_returns_the_lowest_accepted_ticket():
    job = bandit_job(0.3, 20)
    settings = AbcSettings(n_sam=500, epsilon=0.01, block=64)
    res = abc_rl(job, settings)
    k0, k1 = round_range(res.rounds - 1, settings.n_sam)
    everything = compute_tickets(job, k0, k1)
    hits = everything.ticket[everything.distance < res.epsilon]
    assert res.ticket == hits.min()
    for r in range(res.rounds - 1):  # earlier rounds accepted nothing at their level
        a, b = round_range(r, settings.n_sam)
        assert not np.any(compute_tickets(job, a, b).distance < settings.epsilon * 2**r)


def test_the_answer_does_not_depend_on_block_size():
    job = bandit_job(0.3, 20)
    answers = {
        (r.ticket, r.epsilon, r.rounds, tuple(r.theta))
        for b in (1, 7, 64, 1000)
        for r in [abc_rl(job, AbcSettings(n_sam=300, epsilon=0.004, block=b))]
    }
    assert len(answers) == 1


def test_epsilon_doubles_until_something_is_accepted():
    # p ∈ [0.9, 1], observed utility 0: every d ≥ 0.75 w.h.p., so ε = 0.01 … 0.64
    # (rounds 0–6) accept nothing and round 7 (ε = 1.28) accepts its first ticket.
    job = bandit_job(0.0, 200, low=0.9, high=1.0)
    res = abc_rl(job, AbcSettings(n_sam=50, epsilon=0.01, block=10))
    assert res.rounds == 8
    assert res.epsilon == pytest.approx(1.28)
    assert res.ticket == 7 * 50
    assert res.tickets_simulated == 7 * 50 + 10


def test_max_rounds_gives_a_clear_error():
    job = bandit_job(0.0, 200, low=0.9, high=1.0)
    with pytest.raises(
        NoModelAccepted, match=r"no model accepted in 3 rounds of 50 draws.*0.01 to 0.04"
    ):
        abc_rl(job, AbcSettings(n_sam=50, epsilon=0.01, max_rounds=3))


@pytest.mark.parametrize("eps", [0.0, -0.5, float("nan"), float("inf")])
def test_non_positive_or_non_finite_epsilon_is_refused(eps):
    with pytest.raises(ValueError, match="epsilon must be"):
        AbcSettings(epsilon=eps)


def test_other_settings_are_validated():
    with pytest.raises(ValueError, match="n_sam must be an integer ≥ 1, got 0"):
        AbcSettings(n_sam=0)


@pytest.mark.parametrize("env", ["mountain-car", "pendulum"])
def test_early_rejection_never_changes_the_answer(env):
    from abcrl import envs
    from abcrl.sequential import SolveSettings, observe, ticket_job

    sim = envs.make(env)
    answers, steps = [], []
    for early in (False, True):
        abc = AbcSettings(n_sam=100, epsilon=0.005, early_rejection=early)
        s = SolveSettings(n_dat=20, seed=3, statistic="utility", abc=abc)
        data = observe(sim, 20, 3, horizon=s.horizon, gamma=s.gamma)
        job = ticket_job(sim, data, s)
        assert (job.early_rejection is not None) == early
        r = abc_rl(job, abc)
        answers.append((r.ticket, r.theta.tobytes(), r.distance, r.utility, r.rounds, r.epsilon))
        steps.append(r.tickets_simulated)
    assert answers[0] == answers[1]
    assert steps[0] == steps[1]
    assert answers[0][4] > 1  # several ε levels, so later rounds' thresholds were used


def test_a_job_whose_early_rejection_disagrees_with_abc_is_refused():
    from dataclasses import replace

    from abcrl.tickets import EarlyRejection

    job = replace(bandit_job(0.3, 20), early_rejection=EarlyRejection(0.01, 100))
    with pytest.raises(ValueError, match=r"early rejection uses ε₀ 0\.01, N_sam 100"):
        abc_rl(job, AbcSettings(n_sam=200, epsilon=0.01))
    with pytest.raises(ValueError, match="would reject tickets this round accepts"):
        abc_rl_sample(job, 0.05, 0, 100)
    with pytest.raises(ValueError, match=r"epsilon0 must be a finite number > 0"):
        EarlyRejection(0.0, 10)


@pytest.mark.parametrize("k", [1, 4, 1000])
def test_accept_k_keeps_the_lowest_accepted_tickets_of_the_deciding_round(k):
    job = bandit_job(0.3, 20)
    settings = AbcSettings(n_sam=400, epsilon=0.01, block=64, accept=k)
    res = abc_rl(job, settings)
    one = abc_rl(job, AbcSettings(n_sam=400, epsilon=0.01, block=64))
    k0, k1 = round_range(res.rounds - 1, settings.n_sam)
    everything = compute_tickets(job, k0, k1)
    hits = everything.ticket[everything.distance < res.epsilon]
    assert res.posterior.ticket.tolist() == hits[:k].tolist()
    assert (res.ticket, res.rounds, res.epsilon) == (one.ticket, one.rounds, one.epsilon)
    assert np.all(res.posterior.distance < res.epsilon)
    if k == 1000:
        assert len(res.posterior) == hits.size < k  # the whole round's acceptances


def test_a_result_without_a_posterior_sample_keeps_its_one_ticket():
    from abcrl.rejection import AbcResult

    r = AbcResult(7, np.array([0.5, 2.0]), 0.01, -3.0, 0.02, 1, 10)
    assert r.posterior.ticket.tolist() == [7]
    assert r.posterior.theta.tolist() == [[0.5, 2.0]]
    assert (r.posterior.distance[0], r.posterior.utility[0]) == (0.01, -3.0)


def test_the_nearest_rule_keeps_the_k_smallest_distances_of_n_sam_draws():
    job = bandit_job(0.3, 20)
    settings = AbcSettings(n_sam=300, accept=7, nearest=True, early_rejection=False, block=40)
    res = abc_rl(job, settings)
    every = compute_tickets(job, 0, 300)
    # ties (the bandit's distances take few values) go to the lower ticket
    order = np.lexsort((every.ticket, every.distance))[:7]
    assert res.posterior.ticket.tolist() == sorted(every.ticket[order].tolist())
    assert res.ticket == res.posterior.ticket[0] and res.rounds == 1
    assert res.epsilon == every.distance[order].max() and res.tickets_simulated == 300
    assert abc_rl(job, replace(settings, block=300)).posterior.ticket.tolist() == (
        res.posterior.ticket.tolist()
    )


def test_the_nearest_rule_is_refused_beside_early_rejection_or_for_more_than_n_sam():
    with pytest.raises(ValueError, match="accept = 11: the nearest rule keeps at most"):
        AbcSettings(n_sam=10, accept=11, nearest=True)
    job = replace(bandit_job(0.3, 20), early_rejection=EarlyRejection(0.1, 10))
    with pytest.raises(ValueError, match="the nearest rule needs every distance"):
        abc_rl(job, AbcSettings(n_sam=10, epsilon=0.1, nearest=True))
