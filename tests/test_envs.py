import math

import numpy as np
import pytest
from reference import mountain_car_step, pendulum_step

from abcrl import envs
from abcrl.envs import MountainCar, Pendulum
from abcrl.envs.base import columns

MC_STAR = MountainCar.theta_star
PEND_STAR = Pendulum.theta_star


def mc_step(theta, x, v, a, u):
    sim = MountainCar()
    th = columns(1, *[np.array([t]) for t in theta])
    s, r, term = sim.step(
        th, columns(1, np.array([x]), np.array([v])), np.array([a]), np.array([[u]])
    )
    return s[0, 0], s[0, 1], r[0], bool(term[0])


def pend_step(theta, phi, dphi, a, u):
    sim = Pendulum()
    th = columns(1, *[np.array([t]) for t in theta])
    s, r, term = sim.step(
        th, columns(1, np.array([phi]), np.array([dphi])), np.array([a]), np.array([[u]])
    )
    return s[0, 0], s[0, 1], r[0], bool(term[0])


class TestMountainCarByHand:
    def test_push_right_from_the_valley(self):
        # v' = 0 + 0.001·(+1) − 0.0025·cos(−1.5) = 0.000823157…, x' = −0.5 + v'
        x, v, r, term = mc_step(MC_STAR, -0.5, 0.0, 2, 0.5)
        assert v == pytest.approx(0.001 - 0.0025 * 0.0707372016677029, abs=1e-15)
        assert v == pytest.approx(0.000823156996, rel=1e-9)
        assert x == pytest.approx(-0.499176843004, rel=1e-9)
        assert (r, term) == (-1.0, False)

    def test_noise_is_added_to_the_push(self):
        # u = 1 → ν = +noise = 0.2, so push 0 becomes 0.2
        _, v, _, _ = mc_step(MC_STAR, -0.5, 0.0, 1, 1.0)
        assert v == pytest.approx(0.001 * 0.2 - 0.0025 * math.cos(-1.5), abs=1e-15)

    def test_left_wall_stops_the_car(self):
        x, v, r, term = mc_step(MC_STAR, -1.19, -0.02, 0, 0.5)
        assert (x, v, r, term) == (-1.2, 0.0, -1.0, False)

    def test_velocity_is_clipped(self):
        _, v, _, _ = mc_step(MC_STAR, -0.5, 0.0699, 2, 1.0)
        assert v == 0.07
        _, v, _, _ = mc_step(MC_STAR, -0.5, -0.0699, 0, 0.0)
        assert v == -0.07

    def test_goal_ends_the_episode_with_reward_zero(self):
        x, v, r, term = mc_step(MC_STAR, 0.49, 0.02, 2, 0.5)
        assert (x, r, term) == (0.5, 0.0, True)
        assert v == pytest.approx(0.02 + 0.001 - 0.0025 * math.cos(1.47), abs=1e-15)

    def test_goal_follows_the_models_own_x_max(self):
        theta = list(MC_STAR)
        theta[0] = 0.3
        x, _, r, term = mc_step(theta, 0.29, 0.02, 2, 0.5)
        assert (x, r, term) == (0.3, 0.0, True)


class TestPendulumByHand:
    def test_upright_and_still_stays_put(self):
        phi, dphi, r, term = pend_step(PEND_STAR, 0.0, 0.0, 1, 0.5)
        assert (phi, dphi, r, term) == (0.0, 0.0, 1.0, False)

    def test_one_euler_substep_when_dt_is_the_control_interval(self):
        theta = (2.0, 8.0, 0.5, 9.8, 0.0, 0.1)  # n = 1, no noise
        phi0, dphi0 = 0.1, 0.2
        alpha = 1 / 10
        acc = (
            9.8 * math.sin(0.1)
            - 0.5 * alpha * 2.0 * 0.5 * 0.04 * math.sin(0.2)
            - alpha * 50.0 * math.cos(0.1)
        ) / (4 / 3 * 0.5 - alpha * 2.0 * 0.5 * math.cos(0.1) ** 2)
        phi, dphi, r, term = pend_step(theta, phi0, dphi0, 2, 0.5)
        assert phi == pytest.approx(0.1 + 0.1 * 0.2, abs=1e-15)
        assert dphi == pytest.approx(0.2 + 0.1 * acc, abs=1e-14)
        # by hand: (0.978367 − 0.000397 − 4.975021) / (0.666667 − 0.099003) = −7.04123
        assert acc == pytest.approx(-7.04123, rel=1e-5)
        assert (r, term) == (1.0, False)

    def test_falling_past_horizontal_ends_with_reward_zero(self):
        phi, _, r, term = pend_step(PEND_STAR, 1.5, 1.0, 1, 0.5)
        assert phi > math.pi / 2
        assert (r, term) == (0.0, True)
        phi, _, r, term = pend_step(PEND_STAR, -1.5, -1.0, 1, 0.5)
        assert phi < -math.pi / 2 and (r, term) == (0.0, True)

    def test_substeps(self):
        n = Pendulum.substeps(np.array([0.01, 0.005, 0.015, 0.2, 0.1]))
        assert n.tolist() == [10, 20, 7, 1, 1]


@pytest.mark.parametrize(
    "name,ref", [("mountain-car", mountain_car_step), ("pendulum", pendulum_step)]
)
def test_vectorised_step_equals_scalar_reference(name, ref):
    sim = envs.make(name)
    rng = np.random.default_rng(7)
    n = 2000
    theta = sim.default_prior().sample(rng, n)
    low, high = sim.state_bounds(theta)
    state = low + (high - low) * rng.random((n, sim.state_dim))
    # Push some rows to the edges: walls, goal, near-fallen.
    state[:100] = low[:100] + 1e-4
    state[100:200] = high[100:200] - 1e-4
    action = rng.integers(0, sim.n_actions, n)
    u = rng.random((n, sim.step_uniforms))
    nxt, reward, term = sim.step(
        np.asfortranarray(theta), np.asfortranarray(state), action, np.asfortranarray(u)
    )
    for i in range(n):
        (a, b), r, t = ref(theta[i], state[i, 0], state[i, 1], int(action[i]), u[i, 0])
        assert nxt[i, 0] == pytest.approx(a, rel=1e-12, abs=1e-14), i
        assert nxt[i, 1] == pytest.approx(b, rel=1e-12, abs=1e-14), i
        assert (reward[i], bool(term[i])) == (r, t), i
    assert term.any() and not term.all()


@pytest.mark.parametrize("name", ["mountain-car", "pendulum"])
def test_reset_lies_in_the_start_box(name):
    sim = envs.make(name)
    rng = np.random.default_rng(1)
    theta = np.asfortranarray(sim.default_prior().sample(rng, 5000))
    s = sim.reset(theta, rng.random((5000, sim.reset_uniforms)))
    if name == "mountain-car":
        assert np.all(s[:, 0] >= theta[:, 1]) and np.all(s[:, 0] <= theta[:, 0])
        assert np.all(s[:, 1] >= theta[:, 3]) and np.all(s[:, 1] <= theta[:, 2])
    else:
        assert np.all(np.abs(s[:, 0]) <= 0.01) and np.all(np.abs(s[:, 1]) <= 0.001)
        assert np.abs(s[:, 0]).max() > 0.009


def test_registry():
    assert envs.names() == ["mountain-car", "pendulum"]
    assert isinstance(envs.make("pendulum"), Pendulum)
    with pytest.raises(ValueError, match=r"unknown simulator 'cartpole'.*mountain-car, pendulum"):
        envs.make("cartpole")


@pytest.mark.parametrize("cls", [MountainCar, Pendulum])
def test_declarations_are_consistent(cls):
    sim = cls()
    assert len(sim.theta_star) == len(sim.param_names) == sim.default_prior().dim
    assert sim.reward_range[1] - sim.reward_range[0] == 1.0
    low, high = sim.state_bounds(sim.theta_star_array())
    assert low.shape == high.shape == (sim.state_dim,) and np.all(low < high)
    d = sim.describe()
    assert d["name"] == sim.name and d["n_actions"] == 3
