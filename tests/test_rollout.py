import math

import numpy as np
import pytest
from reference import mountain_car_step, pendulum_step

from abcrl import envs
from abcrl.policies import RandomPolicy
from abcrl.rollout import CHUNK_STEPS, episodes_in_model, simulate
from abcrl.seeding import Purpose, stream

REFERENCE = {"mountain-car": mountain_car_step, "pendulum": pendulum_step}


def reference_episode(name, theta, rng, horizon, gamma):
    """One episode in plain Python, reading uniforms in the engine's documented layout."""
    sim = envs.make(name)
    ref = REFERENCE[name]
    u0 = rng.random((sim.reset_uniforms, 1))[:, 0]
    if name == "mountain-car":
        x_max, x_min, v_max, v_min = theta[:4]
        s = (x_min + (x_max - x_min) * u0[0], v_min + (v_max - v_min) * u0[1])
    else:
        s = (0.01 * (2 * u0[0] - 1), 0.001 * (2 * u0[1] - 1))
    total, t, terminal = 0.0, 0, False
    while t < horizon and not terminal:
        chunk = rng.random((CHUNK_STEPS, 2, 1))
        for tc in range(min(CHUNK_STEPS, horizon - t)):
            a = min(int(chunk[tc, 0, 0] * 3), 2)
            s, r, terminal = ref(theta, s[0], s[1], a, chunk[tc, 1, 0])
            total += gamma**t * r
            t += 1
            if terminal:
                break
    return total, t, terminal


@pytest.mark.parametrize("name", ["mountain-car", "pendulum"])
def test_engine_matches_a_plain_python_episode(name):
    sim = envs.make(name)
    prior = sim.default_prior()
    for k in range(6):
        theta = prior.sample(np.random.default_rng(k), 1)[0]
        ep = episodes_in_model(
            sim, theta, 1, RandomPolicy(3), stream(9, Purpose.DATA, k), horizon=459, gamma=0.99
        )
        u, length, term = reference_episode(name, theta, stream(9, Purpose.DATA, k), 459, 0.99)
        assert ep.utility[0] == pytest.approx(u, rel=1e-9, abs=1e-9)
        assert (int(ep.length[0]), bool(ep.terminated[0])) == (length, term)


@pytest.mark.parametrize("name", ["mountain-car", "pendulum"])
def test_a_group_gives_the_same_episodes_alone_or_in_company(name):
    sim = envs.make(name)
    theta = sim.default_prior().sample(np.random.default_rng(0), 3)
    g = 40
    rows = np.repeat(theta, g, axis=0)
    together = simulate(
        sim,
        rows,
        RandomPolicy(3),
        [stream(1, Purpose.TICKET, k) for k in range(3)],
        horizon=459,
        gamma=0.99,
    )
    alone = simulate(
        sim,
        rows[g : 2 * g],
        RandomPolicy(3),
        [stream(1, Purpose.TICKET, 1)],
        horizon=459,
        gamma=0.99,
    )
    assert np.array_equal(together.utility[g : 2 * g], alone.utility)
    assert np.array_equal(together.length[g : 2 * g], alone.length)
    assert len(set(together.length.tolist())) > 3  # episodes really did end at different times


def test_horizon_cuts_are_not_terminal():
    sim = envs.make("mountain-car")
    ep = episodes_in_model(
        sim,
        sim.theta_star_array(),
        50,
        RandomPolicy(3),
        stream(0, Purpose.DATA),
        horizon=10,
        gamma=0.99,
        record=True,
    )
    tr = ep.transitions
    assert len(tr) == ep.length.sum()
    cut = ~ep.terminated
    assert np.all(ep.length[cut] == 10) and cut.sum() > 40
    last = {}
    for i, e in enumerate(tr.episode):
        last[int(e)] = i
    for e in np.flatnonzero(cut):
        assert not tr.terminal[last[e]]
    for e in np.flatnonzero(~cut):
        assert tr.terminal[last[e]] and tr.reward[last[e]] == 0.0


def test_transitions_add_up_to_the_utilities():
    sim = envs.make("pendulum")
    gamma = 0.99
    ep = episodes_in_model(
        sim,
        sim.theta_star_array(),
        200,
        RandomPolicy(3),
        stream(4, Purpose.DATA),
        horizon=459,
        gamma=gamma,
        record=True,
    )
    tr = ep.transitions
    for e in range(200):
        rewards = tr.reward[tr.episode == e]
        assert rewards.size == ep.length[e]
        assert ep.utility[e] == pytest.approx(np.sum(rewards * gamma ** np.arange(rewards.size)))
    # The successor of each step is the next step's state.
    rows = np.flatnonzero(tr.episode == 0)
    assert np.array_equal(tr.next_state[rows[:-1]], tr.state[rows[1:]])


def test_recorded_transitions_are_held_about_once_at_the_peak():
    """Joining the recorded steps frees each field's pieces as it goes, so a plan's
    rollouts peak near one copy of their transitions, not two."""
    import tracemalloc

    sim = envs.make("mountain-car")
    tracemalloc.start()
    try:
        ep = episodes_in_model(
            sim, sim.theta_star_array(), 500, RandomPolicy(3), stream(4, Purpose.PLAN),
            horizon=459, gamma=0.99, start="uniform", record=True,
        )  # fmt: skip
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    tr = ep.transitions
    held = sum(getattr(tr, f).nbytes for f in ("state", "action", "reward", "next_state",
                                                 "terminal", "episode"))  # fmt: skip
    assert len(tr) > 100_000
    assert peak < 1.7 * held, peak / held  # 1.43× here; both copies at once: 2.13×


def test_uniform_starts_cover_the_state_box():
    sim = envs.make("mountain-car")
    theta = sim.default_prior().sample(np.random.default_rng(2), 1)[0]
    ep = episodes_in_model(
        sim,
        theta,
        3000,
        RandomPolicy(3),
        stream(0, Purpose.PLAN),
        horizon=1,
        gamma=0.99,
        start="uniform",
        record=True,
    )
    low, high = sim.state_bounds(theta)
    s = ep.transitions.state
    assert np.all(s >= low) and np.all(s <= high)
    assert np.all((s - low).min(axis=0) < 0.01 * (high - low))
    assert np.all((high - s).min(axis=0) < 0.01 * (high - low))


def test_random_policy_value_in_the_real_pendulum():
    """The pendulum's calibration: 7.8 ± 0.2 (paper Fig. 2 reads about 7.4)."""
    sim = envs.make("pendulum")
    ep = episodes_in_model(
        sim,
        sim.theta_star_array(),
        20000,
        RandomPolicy(3),
        stream(0, Purpose.EVAL),
        horizon=1000,
        gamma=0.99,
    )
    assert 7.6 <= ep.utility.mean() <= 8.0
    assert ep.terminated.all()


def test_geometric_mode_estimates_the_discounted_utility():
    sim = envs.make("pendulum")
    theta = sim.theta_star_array()
    kw = dict(horizon=459, gamma=0.99)
    disc = episodes_in_model(sim, theta, 20000, RandomPolicy(3), stream(0, Purpose.EVAL), **kw)
    geo = episodes_in_model(
        sim, theta, 20000, RandomPolicy(3), stream(1, Purpose.EVAL), geometric=True, **kw
    )
    se = math.hypot(disc.utility.std(), geo.utility.std()) / math.sqrt(20000)
    assert abs(disc.utility.mean() - geo.utility.mean()) < 4 * se
    # Geometric episodes are undiscounted sums: integer utilities, ended by the coin sometimes.
    assert np.array_equal(geo.utility, np.round(geo.utility))
    assert (~geo.terminated).any()


def test_rows_must_split_evenly_over_streams():
    sim = envs.make("pendulum")
    with pytest.raises(ValueError, match="cannot be split evenly"):
        simulate(
            sim,
            np.ones((5, 6)),
            RandomPolicy(3),
            [stream(0, Purpose.DATA)] * 2,
            horizon=5,
            gamma=0.9,
        )
