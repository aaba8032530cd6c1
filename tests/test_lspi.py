import itertools

import numpy as np
import pytest

from abcrl import envs
from abcrl.basis import RBFBasis
from abcrl.lspi import LspiSettings, lspi
from abcrl.planning import evaluate, evaluate_all, plan, side_by_side
from abcrl.policies import EpsilonGreedyPolicy, LinearGreedyPolicy, RandomPolicy, policy_from_dict
from abcrl.rollout import Transitions, episodes_in_model, episodes_in_models
from abcrl.seeding import Purpose, stream


def chain_transitions(repeats=3):
    """States 0…4 on a line; 0 and 4 are terminal, entered with rewards 0.5 and 1."""
    rows = []
    for _ in range(repeats):
        for s in (1, 2, 3):
            for a, step in ((0, -1), (1, +1)):
                s2 = s + step
                r = {0: 0.5, 4: 1.0}.get(s2, 0.0)
                rows.append((s, a, r, s2, s2 in (0, 4)))
    s, a, r, s2, t = map(np.array, zip(*rows, strict=True))
    return Transitions(
        s[:, None].astype(float),
        a,
        r.astype(float),
        s2[:, None].astype(float),
        t,
        np.zeros(len(a), int),
    )


def test_lspi_finds_the_optimal_policy_of_a_small_mdp():
    # γ = 0.5: from 1, left pays 0.5 now, right pays 1·γ² = 0.25 → left;
    # from 2, left 0.5·γ = 0.25 < right 1·γ = 0.5; from 3, right pays 1.
    basis = RBFBasis(np.array([-0.5]), np.array([4.5]), k=5)  # a bump on every state
    res = lspi(chain_transitions(), basis, 2, LspiSettings(gamma=0.5))
    assert res.converged and res.iterations >= 2  # w = 0 starts at "always left"
    states = np.array([[1.0], [2.0], [3.0]])
    assert res.policy.act(states).tolist() == [0, 1, 1]
    q = res.policy.q_values(states)
    np.testing.assert_allclose(q, [[0.5, 0.25], [0.25, 0.5], [0.25, 1.0]], atol=1e-4)


def test_lspi_stops_at_the_iteration_budget():
    basis = RBFBasis(np.array([-0.5]), np.array([4.5]), k=5)
    res = lspi(chain_transitions(), basis, 2, LspiSettings(gamma=0.5, max_iterations=1))
    assert res.iterations == 1 and not res.converged
    # One LSTDQ pass evaluates "always left": Q(s, a) = r + γ Q(s', left).
    q = res.policy.q_values(np.array([[1.0], [2.0], [3.0]]))
    np.testing.assert_allclose(q, [[0.5, 0.125], [0.25, 0.0625], [0.125, 1.0]], atol=1e-4)


def test_rbf_features_match_their_definition():
    basis = RBFBasis(np.array([-1.6, -1.5]), np.array([1.6, 1.5]), k=4)
    rng = np.random.default_rng(0)
    s = rng.uniform(-2, 2, (50, 2))
    f = basis.features(s)
    assert f.shape == (50, 17) and np.all(f[:, 0] == 1.0)
    width = np.array([3.2, 3.0]) / 4
    beta = width / 2
    j = 1
    for i0 in range(4):
        for i1 in range(4):
            c = np.array([-1.6 + (i0 + 0.5) * width[0], -1.5 + (i1 + 0.5) * width[1]])
            expected = np.exp(-0.5 * np.sum(((s - c) / beta) ** 2, axis=1))
            np.testing.assert_allclose(f[:, j], expected, rtol=1e-12)
            j += 1


@pytest.mark.parametrize(("dim", "k"), [(1, 6), (2, 4), (3, 3), (4, 4)])
def test_rbf_features_are_the_products_in_dimension_order_to_the_bit(dim, k):
    """Every feature is ((f₀ f₁) f₂)… of its per-dimension factors, in that order, for a
    row alone and in a batch: the order LSPI's documented answers were computed in."""
    from abcrl.basis import rbf_features

    rng = np.random.default_rng(dim)
    s = rng.uniform(-1.2, 1.2, (300, dim))
    centres, inv_beta = rng.uniform(-1, 1, (dim, k)), rng.uniform(0.5, 3, dim)
    f = rbf_features(s, centres, inv_beta, k)
    assert f.flags.f_contiguous and np.all(f[:, 0] == 1.0)
    factor = np.exp(-0.5 * ((s.T[:, None, :] - centres[:, :, None]) * inv_beta[:, None, None]) ** 2)
    for j, idx in enumerate(itertools.product(range(k), repeat=dim), start=1):
        expected = factor[0, idx[0]].copy()
        for d in range(1, dim):
            expected *= factor[d, idx[d]]
        np.testing.assert_array_equal(f[:, j], expected)
    np.testing.assert_array_equal(rbf_features(s[7:8], centres, inv_beta, k), f[7:8])


def test_policy_round_trips_as_plain_data():
    basis = RBFBasis(np.array([0.0, 0.0]), np.array([1.0, 2.0]))
    pol = LinearGreedyPolicy(basis, np.random.default_rng(1).normal(size=(3, 17)))
    again = policy_from_dict(pol.to_dict())
    s = np.random.default_rng(2).random((100, 2))
    assert np.array_equal(again.act(s), pol.act(s))
    assert policy_from_dict(RandomPolicy(3).to_dict()) == RandomPolicy(3)
    with pytest.raises(ValueError, match="weights must have shape"):
        LinearGreedyPolicy(basis, np.zeros((3, 5)))


def test_ties_go_to_the_lowest_action():
    basis = RBFBasis(np.array([0.0]), np.array([1.0]), k=2)
    assert LinearGreedyPolicy(basis, np.zeros((3, 3))).act(np.array([[0.3], [0.9]])).tolist() == [
        0,
        0,
    ]


@pytest.mark.parametrize("name,floor", [("pendulum", 95.0), ("mountain-car", -45.0)])
def test_planning_in_the_true_model(name, floor):
    sim = envs.make(name)
    res = plan(sim, sim.theta_star_array(), n_rol=2000, horizon=459, seed=3)
    value = evaluate(sim, res.policy, episodes=1000, horizon=1000, gamma=0.99, seed=3)
    random_value = evaluate(sim, RandomPolicy(3), episodes=1000, horizon=1000, gamma=0.99, seed=3)
    assert value >= floor, value
    assert value > random_value + 10


def test_greedy_actions_do_not_depend_on_the_batch():
    basis = RBFBasis(np.array([-1.6, -1.5]), np.array([1.6, 1.5]))
    pol = LinearGreedyPolicy(basis, np.random.default_rng(3).normal(size=(3, 17)) * 1e3)
    s = np.random.default_rng(4).uniform(-2, 2, (64, 2))
    together = pol.q_values(s)
    for i in range(0, 64, 7):
        assert np.array_equal(pol.q_values(s[i : i + 1])[0], together[i])


def test_lspi_settings_are_checked():
    with pytest.raises(ValueError, match="ridge must be a finite number > 0"):
        LspiSettings(ridge=0.0)
    with pytest.raises(
        ValueError, match=r"max_iterations must be an integer in 1 … 10000, got 2\.5"
    ):
        LspiSettings(max_iterations=2.5)
    with pytest.raises(ValueError, match=r"rbf_per_dim must be an integer in 1 … 64, got 65"):
        LspiSettings(rbf_per_dim=65)
    with pytest.raises(ValueError, match=r"select_iterates must be an integer in 2 … 10000, got 1"):
        LspiSettings(select_iterates=1)


def test_planning_is_identical_whatever_the_blas_thread_count():
    import json
    import os
    import subprocess
    import sys

    code = (
        "import json, numpy as np; from abcrl import envs; from abcrl.planning import plan; "
        "s = envs.make('mountain-car'); "
        "r = plan(s, s.theta_star_array(), n_rol=300, horizon=459, seed=1); "
        "print(json.dumps(r.policy.weights.tolist()))"
    )
    out = []
    for threads in ("1", "2"):
        env = dict(os.environ, OPENBLAS_NUM_THREADS=threads, OMP_NUM_THREADS=threads)
        proc = subprocess.run(
            [sys.executable, "-c", code],
            capture_output=True,
            text=True,
            env=env,
            check=True,
            timeout=120,
        )
        out.append(json.loads(proc.stdout))
    assert out[0] == out[1]


def test_select_keeps_the_better_member_of_an_lspi_two_cycle():
    """A model where LSPI alternates 6 / 100 / 6 … and stops on a bad iterate."""
    sim = envs.make("pendulum")
    theta = np.array([1.141, 5.038, 0.724, 10.994, 0.009, 0.010])

    def own_value(settings):
        res = plan(sim, theta, n_rol=2000, horizon=459, seed=0, settings=settings)
        ep = evaluate_in(sim, theta, res.policy)
        return res, ep

    spec, v_spec = own_value(LspiSettings(select_episodes=0))
    picked, v_pick = own_value(LspiSettings())  # the default judges the cycle
    assert not spec.converged and spec.iterations == 25
    assert v_spec < 20 and v_pick > 90
    assert np.array_equal(picked.policy.weights, spec.previous.weights)


def evaluate_in(sim, theta, policy):
    from abcrl.rollout import episodes_in_model
    from abcrl.seeding import Purpose, stream

    ep = episodes_in_model(
        sim, theta, 200, policy, stream(5, Purpose.EVAL), horizon=1000, gamma=0.99
    )
    return float(ep.utility.mean())


def test_two_threads_planning_at_once_plan_as_one_alone():
    """Of two LSPIs on threads of one process, the first to start, finishing first, gave
    BLAS its threads back while the other was still iterating (the count is process-wide,
    and only the first thread may change it): a cluster's services in one process
    planned 1e-13 apart from solve."""
    import os
    import threading

    from abcrl.rollout import episodes_in_model
    from abcrl.seeding import Purpose, stream

    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("one core here: BLAS would have no threads to give back")
    sim = envs.make("mountain-car")
    star = sim.theta_star_array()
    settings = LspiSettings(select_episodes=0)
    ep = episodes_in_model(
        sim, star, 300, RandomPolicy(sim.n_actions), stream(1, Purpose.PLAN),
        horizon=459, gamma=settings.gamma, start="uniform", record=True,
    )  # fmt: skip
    basis = RBFBasis(*sim.state_bounds(star), settings.rbf_per_dim)
    alone = lspi(ep.transitions, basis, sim.n_actions, settings).policy.weights
    long_inside, short_done, out = threading.Event(), threading.Event(), {}

    def long_waits() -> bool:  # between its iterations: the short one ends meanwhile
        long_inside.set()
        short_done.wait(60)
        return False

    def long() -> None:
        out["w"] = lspi(ep.transitions, basis, sim.n_actions, settings, long_waits).policy.weights

    thread = threading.Thread(target=long)

    def short_waits() -> bool:  # the short one started first; the long one starts now
        if not thread.is_alive() and not long_inside.is_set():
            thread.start()
            long_inside.wait(60)
        return False

    small = ep.transitions  # any data: it only has to start first and end first
    lspi(small, basis, sim.n_actions, LspiSettings(max_iterations=1), short_waits)
    short_done.set()
    thread.join(120)
    assert np.array_equal(out["w"], alone)


def test_a_plan_that_cannot_have_one_blas_thread_says_so(monkeypatch):
    """Raised by this (controlling) thread after the import, the count cannot be lowered
    from another thread: a plan there warns instead of differing in silence."""
    import os
    import threading
    import warnings

    from threadpoolctl import threadpool_limits

    from abcrl import blas

    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("one core here: BLAS cannot be given two threads")
    monkeypatch.setattr(blas, "_warned", threading.Event())
    sim = envs.make("mountain-car")
    basis = RBFBasis(*sim.state_bounds(sim.theta_star_array()), 2)
    data = episodes_in_model_small(sim)
    caught: list[warnings.WarningMessage] = []

    def plan_on_a_thread() -> None:
        with warnings.catch_warnings(record=True) as got:
            warnings.simplefilter("always")
            lspi(data, basis, sim.n_actions, LspiSettings(max_iterations=1))
        caught.extend(got)

    with threadpool_limits(2, user_api="blas"):
        for _ in range(2):  # once is enough
            thread = threading.Thread(target=plan_on_a_thread)
            thread.start()
            thread.join(60)
    assert [str(w.message)[:24] for w in caught] == ["BLAS runs on 2 threads h"]


def episodes_in_model_small(sim):
    from abcrl.rollout import episodes_in_model
    from abcrl.seeding import Purpose, stream

    return episodes_in_model(
        sim, sim.theta_star_array(), 5, RandomPolicy(sim.n_actions), stream(1, Purpose.PLAN),
        horizon=50, gamma=0.99, start="uniform", record=True,
    ).transitions  # fmt: skip


def test_policies_judged_side_by_side_get_the_numbers_they_get_alone():
    """Planning judges LSPI's iterates, and solve evaluates its policies, in one batch per
    uniforms count (PolicyPerGroup): each policy's value is the one its own batch gives,
    to the last bit, whatever else shares the batch."""
    sim = envs.make("mountain-car")
    basis = RBFBasis(np.array([-1.2, -0.07]), np.array([0.6, 0.07]), 4)
    rng = np.random.default_rng(2)
    linear = [LinearGreedyPolicy(basis, rng.normal(size=(3, 17))) for _ in range(3)]
    policies = [*linear, RandomPolicy(3), EpsilonGreedyPolicy(linear[0], 0.2)]
    ev = {"horizon": 150, "gamma": 0.99}
    alone = [float(episodes_in_model(sim, sim.theta_star_array(), 30, p, stream(4, Purpose.EVAL),
                                     **ev).utility.mean()) for p in policies]  # fmt: skip
    assert len(set(alone)) == len(alone)  # the policies differ, so a mix-up would show
    assert evaluate_all(sim, policies, episodes=30, seed=4, **ev) == alone
    models = np.tile(sim.theta_star_array(), (3, 1))
    models[:, 5] = [0.0020, 0.0025, 0.0030]  # gravity
    alone = [float(episodes_in_models(sim, models, 40, p, stream(9, Purpose.PLAN, 1),
                                      **ev).utility.mean()) for p in linear]  # fmt: skip
    assert side_by_side(sim, models, linear, 40, lambda: stream(9, Purpose.PLAN, 1), **ev) == alone
    with pytest.raises(ValueError, match="same number of uniforms"):
        side_by_side(sim, models, policies[2:4], 40, lambda: stream(9, Purpose.PLAN), **ev)


def _succ_of(basis, next_state):
    from abcrl.lspi import Successors

    sa = Successors(np.arange(next_state.shape[0]), basis.n_features)
    sa.keep(basis.features(next_state))
    return sa


def test_greedy_answers_are_the_float64_answers_even_at_near_ties():
    """LSPI screens greedy answers with a float32 copy of the successors' features; rows
    its rounding could flip are answered from float64 features, so every answer is the
    float64 one: here actions 0 and 1 differ by far less than float32 can see, and
    action 2 ties action 0 exactly (the lowest action wins)."""
    from abcrl.lspi import _exact_greedy

    basis = RBFBasis(np.array([-1.2, -0.07]), np.array([0.6, 0.07]))
    s = np.random.default_rng(5).uniform([-1.2, -0.07], [0.6, 0.07], (5000, 2))
    w = np.random.default_rng(6).normal(size=(3, 17)) * 50
    w[1] = w[0]
    w[1, 3] += 1e-9  # ψ_3 ≥ 0: action 1 is above action 0 by less than 1e-9
    w[2] = w[0]
    exact = _exact_greedy(basis.features(s), w)
    screened = _succ_of(basis, s).greedy(basis, s, w)
    assert np.array_equal(screened, exact)
    # Action 1 where 1e-9·ψ_3 moves q in float64, else a tie that action 0 wins.
    assert set(exact.tolist()) == {0, 1}
    far = np.random.default_rng(7).normal(size=(3, 17)) * 50  # no near-ties
    assert np.array_equal(
        _succ_of(basis, s).greedy(basis, s, far), np.argmax(basis.features(s) @ far.T, axis=1)
    )


def test_lspi_keeps_no_float64_features_of_all_its_transitions():
    """A mountain-car plan's 730,000 transitions had 190 MB of features kept whole; LSPI
    now keeps a float32 copy of the successors' (a quarter of that) and makes the rest in
    pieces. Peak Python-traced memory, which does not depend on the machine's load."""
    import tracemalloc

    n = 200_000
    rng = np.random.default_rng(0)
    s = rng.uniform([-1.2, -0.07], [0.6, 0.07], (n, 2))
    s2 = np.clip(s + rng.normal(0, 0.01, (n, 2)), [-1.2, -0.07], [0.6, 0.07])
    tr = Transitions(s, rng.integers(0, 3, n), -np.ones(n), s2, rng.random(n) < 0.01,
                     np.zeros(n, np.int64))  # fmt: skip
    basis = RBFBasis(np.array([-1.2, -0.07]), np.array([0.6, 0.07]))
    all_features = 2 * n * basis.n_features * 8  # 54 MB
    tracemalloc.start()
    try:
        res = lspi(tr, basis, 3, LspiSettings(max_iterations=4))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert res.iterations >= 2
    assert peak < 0.8 * all_features, peak / 2**20  # kept whole: 1.2×


def test_lspi_refuses_a_basis_too_large_for_its_limits():
    """A 64-per-dimension grid on a 2-D state has 4097 features per action: A would be
    12,291² (1.2 GB) and each iteration a solve of that size."""
    basis = RBFBasis(np.array([-0.5, -0.5]), np.array([4.5, 4.5]), k=64)
    c = chain_transitions()
    two_d = np.hstack([c.state, c.state]), np.hstack([c.next_state, c.next_state])
    tr = Transitions(two_d[0], c.action, c.reward, two_d[1], c.terminal, c.episode)
    with pytest.raises(ValueError, match=r"LSPI's weights, actions × \(1 \+ K\^D\) = 3 × 4097"):
        lspi(tr, basis, 3)


def test_subnormal_weights_get_the_float64_answer():
    """Weights near 2⁻¹⁰⁷⁴ make float64's own products underflow: a one-ulp gap from the
    float32 copy is no proof (found by a helper's attack)."""
    from abcrl.lspi import _exact_greedy

    basis = RBFBasis(np.array([-1.0]), np.array([1.0]), k=4)
    s = np.array([[-0.45564750061774034]])  # ψ_1 = 0.5000000147 (float32: 0.5)
    w = np.zeros((2, 5))
    w[0, 1] = w[1, 0] = 2.0**-1074
    assert (
        _succ_of(basis, s).greedy(basis, s, w).tolist()
        == _exact_greedy(basis.features(s), w).tolist()
    )


def test_the_lspi_baseline_on_the_data_is_checked_before_any_work():
    """LSPI on the observed episodes has the same limits as the planner's (found by a
    helper: it failed with a traceback after the whole ABC run)."""
    from abcrl.sequential import SolveSettings

    settings = SolveSettings(n_dat=6000, n_rol=100, lspi=LspiSettings(rbf_per_dim=16))
    with pytest.raises(ValueError, match=r"LSPI's cells, N_dat × H × \(1 \+ K\^D\) = 2,754,000"):
        settings.check_planning(envs.make("mountain-car"))
