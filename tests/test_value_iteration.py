"""Grid value iteration: its values, its policy, its wire form and its limits."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from abcrl import envs
from abcrl.envs.base import Simulator, columns
from abcrl.files.outdir import policy_arrays, policy_from_npz
from abcrl.grid import Grid
from abcrl.net.codec import ProtocolError, encode_array, pack
from abcrl.net.messages import decode, encode, policy_fields, policy_of
from abcrl.planning import evaluate, plan_model
from abcrl.policies import GridGreedyPolicy, policy_from_dict
from abcrl.sequential import SolveSettings, policy_from_record, policy_record
from abcrl.value_iteration import GridSettings, check_grid_size, value_iteration


class Chain(Simulator):
    """x on [0, 4]; actions step left or right by θ; 0 and 4 end it, paying 0.5 and 1."""

    name = "chain"
    param_names = ("step",)
    theta_star = (1.0,)
    state_names = ("x",)
    n_actions = 2
    reward_range = (0.0, 1.0)
    reset_uniforms = 1
    step_uniforms = 1

    def state_bounds(self, theta):
        shape = (*np.shape(theta)[:-1], 1)
        return np.zeros(shape), np.full(shape, 4.0)

    def reset(self, theta, u):
        return columns(theta.shape[0], 4.0 * u[:, 0])

    def step(self, theta, state, action, u):
        x = np.clip(state[:, 0] + np.where(action == 1, theta[:, 0], -theta[:, 0]), 0.0, 4.0)
        left, right = x <= 0.0, x >= 4.0
        reward = np.where(right, 1.0, np.where(left, 0.5, 0.0))
        return columns(x.size, x), reward, left | right


def test_value_iteration_finds_the_optimal_values_of_a_small_mdp():
    # γ = 0.5: from 1, left pays 0.5 now, right 1·γ² = 0.25; from 2, left 0.25 < right 0.5;
    # from 3, right pays 1 (the values LSPI's test derives for the same chain).
    res = value_iteration(
        Chain(), np.array([1.0]), gamma=0.5, seed=0, settings=GridSettings(cells=5, samples=1)
    )
    assert res.converged
    states = np.array([[1.0], [2.0], [3.0]])
    np.testing.assert_allclose(
        res.policy.q_values(states), [[0.5, 0.25], [0.25, 0.5], [0.25, 1.0]], atol=1e-4
    )
    assert res.policy.act(states).tolist() == [0, 1, 1]


def test_the_grid_interpolates_linear_functions_exactly_and_clips_outside_its_box():
    grid = Grid(np.array([-1.0, 0.0]), np.array([1.0, 2.0]), cells=5)
    pts = grid.points()
    assert pts.shape == (25, 2) and pts[1].tolist() == [-1.0, 0.5]  # last dimension fastest
    table = np.vstack([3 * pts[:, 0] - pts[:, 1] + 1, np.ones(25)])
    s = np.random.default_rng(0).uniform([-1, 0], [1, 2], (100, 2))
    got = grid.interpolate(table, s)
    np.testing.assert_allclose(got[:, 0], 3 * s[:, 0] - s[:, 1] + 1, atol=1e-12)
    np.testing.assert_allclose(got[:, 1], 1.0, atol=1e-12)
    outside = grid.interpolate(table, np.array([[5.0, -3.0]]))
    np.testing.assert_allclose(outside[0, 0], 3 * 1.0 - 0.0 + 1)  # clipped to (1, 0)


def test_value_iteration_in_the_true_mountain_car_beats_lspis_ceiling():
    """LSPI planning in the true mountain car reaches −39.6 to −40.6 (4×4 RBFs); the grid
    reaches about −36 (docs/results.md#planners)."""
    sim = envs.make("mountain-car")
    res = value_iteration(
        sim, sim.theta_star_array(), gamma=0.99, seed=1, settings=GridSettings(cells=51)
    )
    assert res.converged and -37.0 < res.value < -35.0
    value = evaluate(sim, res.policy, episodes=300, horizon=1000, gamma=0.99, seed=7)
    assert value > -37.5


def test_the_same_request_gives_the_same_table_and_a_row_acts_as_in_any_batch():
    sim = envs.make("pendulum")
    how = dict(planner="value-iteration", n_rol=1, horizon=459, seed=3,
               grid=GridSettings(cells=21, samples=2))  # fmt: skip
    a = plan_model(sim, sim.theta_star_array(), **how)
    b = plan_model(sim, sim.theta_star_array(), **how)
    assert a.policy.q.tobytes() == b.policy.q.tobytes()
    states = np.random.default_rng(1).uniform(-1, 1, (500, 2))
    whole = a.policy.act(states)
    assert [int(a.policy.act(states[i : i + 1])[0]) for i in range(0, 500, 37)] == whole[
        ::37
    ].tolist()


def test_a_grid_policy_travels_bit_for_bit_in_every_form():
    sim = envs.make("mountain-car")
    res = value_iteration(
        sim, sim.theta_star_array(), gamma=0.99, seed=0, settings=GridSettings(cells=11)
    )
    pol = res.policy
    for back in every_form(res):
        assert isinstance(back, GridGreedyPolicy)
        assert back.q.tobytes() == pol.q.tobytes() and back.grid.to_dict() == pol.grid.to_dict()


def every_form(res) -> tuple:
    """A plan's policy back from the plan reply on the wire, its plain dict, policy.npz's
    arrays and the result's record."""
    pol = res.policy
    body = {"job": "j", "iterations": res.iterations, "converged": res.converged}
    _, msg = decode(encode("plan_reply", {**body, **policy_fields(pol)}), "plan_reply")
    return (
        policy_of(msg),
        policy_from_dict(pol.to_dict()),
        policy_from_npz(policy_arrays(pol)),
        policy_from_record(policy_record(res)),
    )


@pytest.mark.parametrize(
    ("change", "named"),
    [
        (lambda m: m.pop("q"), "needs basis and weights, grid and q"),
        (lambda m: m.update(weights=np.zeros((3, 17))), "needs basis and weights, grid and q"),
        (lambda m: m.update(q=np.zeros((3, 120))), "does not match the grid"),
        (lambda m: m["grid"].update(cells=1), "cells"),
    ],
)
def test_a_malformed_grid_plan_reply_is_refused(change, named):
    grid = Grid(np.array([0.0, 0.0]), np.array([1.0, 1.0]), cells=11)
    msg = {"job": "j", "iterations": 1, "converged": True}
    msg.update(policy_fields(GridGreedyPolicy(grid, np.zeros((3, 121)))))
    change(msg)
    with pytest.raises(ProtocolError, match=named):
        decode(_raw(msg), "plan_reply")


def _raw(msg: dict) -> bytes:
    """The reply packed without encode's own check: a hostile planner's bytes."""
    wire = {k: (encode_array(v) if isinstance(v, np.ndarray) else v) for k, v in msg.items()}
    return pack("plan_reply", wire)


def test_grids_too_large_or_of_too_many_dimensions_are_refused_by_name():
    with pytest.raises(ValueError, match=r"has 4: use --planner lspi or fqi"):
        check_grid_size(GridSettings(), 4, 2)
    with pytest.raises(ValueError, match=r"grid points × actions \(2000\^2 × 3\)"):
        check_grid_size(GridSettings(cells=2000), 2, 3)
    with pytest.raises(ValueError, match="simulated transitions"):
        check_grid_size(GridSettings(cells=500, samples=64), 2, 3)
    with pytest.raises(ValueError, match="planner"):
        SolveSettings(planner="mcts")


def test_planning_in_three_posterior_models_pooled_saves_a_run_the_first_model_loses():
    """Pendulum, N_dat 20, utility, seed 1: the accepted model's own plan balances for
    part of an episode (58.5); pooled with the next two models' successors it balances."""
    from abcrl.rejection import AbcSettings
    from abcrl.sequential import solve

    st = SolveSettings(
        seed=1, n_dat=20, n_trj=50, statistic="utility", plan_models=3,
        abc=AbcSettings(n_sam=200, nearest=True, accept=3), planner="value-iteration",
        grid=GridSettings(cells=21), eval_episodes=50,
    )  # fmt: skip
    sim = envs.make("pendulum")
    pooled, alone = solve(sim, st), solve(sim, replace(st, plan_models=1))
    assert pooled["plan_models"] == {"asked": 3, "tickets": pooled["posterior"]["ticket"]}
    assert pooled["accepted"] == alone["accepted"] and "plan_models" not in alone
    assert alone["values"]["abc_lspi"] < 70 < 99 < pooled["values"]["abc_lspi"]


def test_a_pool_of_one_model_is_that_model_and_lspi_pools_rollouts_over_the_union_box():
    sim = envs.make("mountain-car")
    star = sim.theta_star_array()
    how = dict(n_rol=50, horizon=100, seed=2)
    for planner in ("lspi", "value-iteration"):
        one = plan_model(sim, star, planner=planner, grid=GridSettings(cells=11), **how)
        pool = plan_model(sim, star[None], planner=planner, grid=GridSettings(cells=11), **how)
        assert one.policy.to_dict() == pool.policy.to_dict()
    wide = star.copy()
    wide[0] = 0.6  # x_max
    pool = plan_model(sim, np.vstack([star, wide]), planner="lspi", **how)
    assert pool.policy.basis.high[0] == 0.6 and pool.policy.basis.low[0] == -1.2


@pytest.mark.parametrize(
    ("models", "named"),
    [
        (np.zeros((1, 7)), "1 rows: must be 2 … 64"),
        (np.zeros((3, 6)), "must be θ's length"),
        (np.ones((3, 7)), "the first row must be θ itself"),
    ],
)
def test_a_plan_request_with_malformed_models_is_refused(models, named):
    req = {
        "job": "j", "simulator": "mountain-car", "theta": np.zeros(7), "n_rol": 10,
        "horizon": 10, "seed": 0, "lspi": {}, "models": models, "code": "0", "nonce": "0" * 32,
    }  # fmt: skip
    wire = {k: (encode_array(v) if isinstance(v, np.ndarray) else v) for k, v in req.items()}
    with pytest.raises(ProtocolError, match=named):
        decode(pack("plan_request", wire), "plan_request")


class CornerNaN(Chain):
    """The chain, with a NaN reward from its left end only: a grid point the contract's
    random rows are unlikely to start at."""

    name = "corner-nan"

    def step(self, theta, state, action, u):
        s2, r, t = super().step(theta, state, action, u)
        return s2, np.where(state[:, 0] == 0.0, np.nan, r), t


def test_a_simulator_giving_nan_at_a_grid_point_is_named_not_a_traceback():
    from abcrl.user_errors import SimulatorError

    with pytest.raises(SimulatorError, match=r"corner-nan.step gave a non-finite reward"):
        value_iteration(CornerNaN(), np.array([1.0]), gamma=0.5, seed=0,
                        settings=GridSettings(cells=5, samples=1))  # fmt: skip


def test_substeps_count_against_the_planners_work_limit():
    with pytest.raises(ValueError, match=r"1000 substeps.*exceeds the limit of 100,000,000"):
        check_grid_size(GridSettings(), 2, 3, models=1, step_cost=1000.0)
    check_grid_size(GridSettings(), 2, 3, models=1, step_cost=20.0)  # the pendulum's: fine


def test_logged_grid_policies_are_bounded_by_what_a_job_carries():
    from abcrl.sequential import ticket_job
    from abcrl.tickets import LoggedPolicy

    sim = envs.make("mountain-car")
    grid = Grid(np.array([-1.2, -0.07]), np.array([0.5, 0.07]), cells=600)  # 3 × 360,000
    big = LoggedPolicy(GridGreedyPolicy(grid, np.zeros((3, 360_000))), 5, -50.0, 100)
    st = SolveSettings(statistic="utility", n_dat=5)
    with pytest.raises(ValueError, match=r"hold 1,080,0\d\d values.*at most 1,000,000"):
        ticket_job(sim, (big,), st)


def test_grid_policies_are_checked_against_the_simulator_and_npz_damage_is_named(tmp_path):
    from abcrl.cli.data import _policy_npz
    from abcrl.files.datafile import check_policy
    from abcrl.files.outdir import save_policy

    sim = envs.make("mountain-car")
    flat = Grid(np.zeros(3), np.ones(3), cells=3)
    with pytest.raises(ValueError, match="a grid over 3 state variables; mountain-car has 2"):
        check_policy(GridGreedyPolicy(flat, np.zeros((3, 27))), sim)
    res = value_iteration(sim, sim.theta_star_array(), gamma=0.99, seed=0,
                          settings=GridSettings(cells=5))  # fmt: skip
    save_policy(tmp_path / "policy.npz", res.policy)  # data generate --policy takes it
    assert _policy_npz(tmp_path / "policy.npz").q.tobytes() == res.policy.q.tobytes()
    arrays = policy_arrays(res.policy)
    with pytest.raises(ValueError, match=r"policy\.npz does not hold a policy"):
        policy_from_npz({**arrays, "cells": np.array(np.inf)})
    with pytest.raises(ValueError, match=r"cells must be one integer, got float64"):
        policy_from_npz({**arrays, "cells": np.array(5.7)})  # not quietly 5


def test_integers_in_a_logged_policy_stay_integers_on_the_wire():
    from abcrl.net.codec import plain

    back = plain()({"grid": {"cells": 150, "low": [0.5]}, "n_actions": 3}, "p")
    assert back == {"grid": {"cells": 150, "low": [0.5]}, "n_actions": 3}
    assert isinstance(back["grid"]["cells"], int) and isinstance(back["grid"]["low"][0], float)
