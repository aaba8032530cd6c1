"""A gymnasium classic-control environment as the simulator class, end to end."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gymnasium")

from cluster import ABCRL, Cluster, same_answer

JOB = Path(__file__).with_name("data") / "cartpole.toml"


def abcrl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*ABCRL, *args], capture_output=True, text=True, timeout=600)


#: The job file's plan at a third of its rollouts and half its judging: still ≈ 99 (the
#: file's own settings are docs/gymnasium.md's), in half the time.
LIGHTER = ("--nrol", "600", "--lspi-select", "10")


def test_cartpole_runs_on_two_samplers_as_in_solve_and_plans_better_than_random():
    solved = abcrl("solve", str(JOB), *LIGHTER, "--json")
    assert solved.returncode == 0, solved.stderr
    ran = abcrl("run", str(JOB), *LIGHTER, "--samplers", "2", "--json", "--no-journal")
    assert ran.returncode == 0, ran.stderr
    a, b = json.loads(solved.stdout), json.loads(ran.stdout)
    same_answer(a, b)
    assert a["env"] == "gymnasium:CartPole-v1"
    assert 0.25 <= a["accepted"]["theta"][0] <= 0.75  # length, from the default prior
    assert a["values"]["abc_lspi"] > a["values"]["random"] + 20
    assert sum(w["tickets"] for w in b["workers"].values()) == b["tickets_simulated"]


#: θ = CartPole's pole half-length, the constant the random policy's utility
#: sees best (benchmarks/posterior_concentration.py; docs/gymnasium.md).
LENGTH_STAR, PRIOR_MEAN_ERROR = 0.5, 0.125  # default prior U(0.25, 0.75): E|θ − θ*|


def test_the_cartpole_posterior_concentrates_on_the_true_length_as_ndat_grows(tmp_path):
    """Through ``abcrl run`` on two samplers: up to 20 accepted θ per job, N_dat 10 vs 1000."""
    c = Cluster(tmp_path)
    try:
        for name in ("s-1", "s-2"):
            c.sampler(name, "--allow", "gymnasium")
        c.planner("p-1", "--allow", "gymnasium")
        error: dict[int, list[float]] = {}
        for n_dat in (10, 1000):
            for seed in (1, 2):
                run = c.run([
                    str(JOB), "--ndat", str(n_dat), "--seed", str(seed), "--ntrj", "50",
                    "--epsilon", "0.05", "--accept", "20", "--nrol", "200", "--lspi-select", "0",
                    "--eval-episodes", "5", "--no-journal",
                ], label=f"run-{n_dat}-{seed}")  # fmt: skip
                out = run.json(timeout=300)
                theta = [t[0] for t in out["posterior"]["theta"]]
                assert 1 <= len(theta) <= 20  # up to K: the deciding round may accept fewer
                done = sum(w["tickets"] for w in out["workers"].values())
                assert done == out["tickets_simulated"]
                mean_error = sum(abs(t - LENGTH_STAR) for t in theta) / len(theta)
                error.setdefault(n_dat, []).append(mean_error)
    finally:
        c.stop()
    few, many = (sum(error[n]) / len(error[n]) for n in (10, 1000))
    print(f"mean |θ − θ*|: N_dat 10 {few:.4f}, N_dat 1000 {many:.4f}")
    assert many < 0.5 * few, error
    assert many < 0.5 * PRIOR_MEAN_ERROR, error


def test_a_worker_without_allow_gymnasium_refuses_a_gymnasium_job(tmp_path):
    c = Cluster(tmp_path)
    try:
        c.sampler("s-1")  # built-ins only
        c.planner("p-1")
        run = c.run([str(JOB), "--no-journal", "--timeout", "20"])
        assert run.finish(timeout=120) == 1
        assert "start the worker with --allow gymnasium" in run.lines[-1]
    finally:
        c.stop()


def test_gymnasium_state_names_are_checked_against_the_observation(tmp_path):
    job = JOB.read_text().replace('"theta", "theta_dot"]', '"theta"]')
    (tmp_path / "job.toml").write_text(job)
    proc = abcrl("solve", str(tmp_path / "job.toml"))
    assert proc.returncode == 2
    assert "state_names has 3 names for a 4-component state (unwrapped.state)" in proc.stderr


def test_a_users_own_registered_environment_runs_on_a_cluster_as_in_solve(tmp_path):
    """Its module registers it; only in-process abcrl.solve after an import could use it
    (the CLI refused 'module:ID', and workers never imported the module)."""
    job = tmp_path / "walk.toml"
    job.write_text(
        'simulator = "gymnasium:abcrl-test/PluginWalk-v0"\nseed = 1\nn_dat = 10\n'
        '[gymnasium]\nmodule = "plugins.gym_walk"\nparams = ["drift"]\n'
        "reward_range = [-1.0, 0.0]\n[statistic]\nname = \"utility\"\nn_trj = 10\n"
        "[abc]\nn_sam = 200\naccept = 10\nnearest = true\n[lspi]\nn_rol = 300\n"
        "[evaluation]\nepisodes = 50\nhorizon = 200\n"
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parent)}
    def command(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [*ABCRL, *args, str(job), "--json"],
            capture_output=True, text=True, timeout=600, env=env,
        )  # fmt: skip

    out = [command("solve"), command("run", "--samplers", "2", "--no-journal")]
    assert [o.returncode for o in out] == [0, 0], out[1].stderr
    same_answer(json.loads(out[0].stdout), json.loads(out[1].stdout))
    assert json.loads(out[0].stdout)["values"]["abc_lspi"] > -10  # it gets out (random: −25)


def test_a_module_registering_an_environment_is_judged_by_the_allow_list_before_import():
    from abcrl import envs

    config = {"params": ["drift"], "module": "abcrl_test_never_imported"}
    with pytest.raises(envs.SimulatorNotAllowed, match="registered by module abcrl_test_never"):
        envs.make("gymnasium:Walk-v0", envs.Allow(("gymnasium",)), config)
    with pytest.raises(ValueError, match="cannot import module 'abcrl_test_never_imported'"):
        envs.make("gymnasium:Walk-v0", config=config)


def test_state_bounds_given_the_wrong_way_round_are_refused_naming_them():
    """low and high swapped were taken, and blamed on the prior's first draw."""
    from abcrl.envs.gym_adapter import GymSimulator

    low, high = CARTPOLE["low"], CARTPOLE["high"]
    with pytest.raises(ValueError, match=r"low must be below high in every component; "
                                         r"component 0: low 2\.4, high -2\.4"):  # fmt: skip
        GymSimulator("CartPole-v1", ["length"], low=high, high=low)


def test_a_gymnasium_simulator_needs_its_parameters():
    proc = abcrl("solve", "--env", "gymnasium:CartPole-v1", "--ndat", "5")
    assert proc.returncode == 2
    assert "a gymnasium simulator needs its θ attributes" in proc.stderr


def test_judging_all_lspi_iterates_rescues_cartpole_planning_in_the_true_model():
    """CartPole's LSPI wanders (iterates worth 10 … 99); the last two can both be bad."""
    import numpy as np

    from abcrl import envs
    from abcrl.lspi import LspiSettings
    from abcrl.planning import evaluate, plan

    config = {"params": ["length"], "low": [-2.4, -3.0, -0.21, -3.5]}
    config |= {"high": [2.4, 3.0, 0.21, 3.5], "reward_range": [0.0, 1.0]}
    sim = envs.make("gymnasium:CartPole-v1", envs.Allow(("gymnasium",)), config)

    def value(select_iterates: int) -> float:
        settings = LspiSettings(select_iterates=select_iterates)
        res = plan(sim, np.array([0.5]), n_rol=2000, horizon=459, seed=2, settings=settings)
        assert not res.converged and len(res.earlier) == select_iterates - 1
        return evaluate(sim, res.policy, episodes=30, horizon=500, gamma=0.99, seed=2)

    assert value(2) < 20 < 90 < value(25)


def gym_trajectory(env_id: str, constants: dict, derive, seed: int, actions) -> np.ndarray:
    """States of gymnasium's own environment with ``constants`` set and derived by hand."""
    import gymnasium

    env = gymnasium.make(env_id).unwrapped
    for k, v in constants.items():
        setattr(env, k, v)
    derive(env)
    env.reset(seed=seed)
    states = [np.array(env.state, dtype=np.float64)]
    for a in actions:
        env.step(int(a))
        states.append(np.array(env.state, dtype=np.float64))
    return np.array(states)


def adapter_trajectory(
    env_id: str, constants: dict, seed: int, actions, vector: bool | None = False
) -> np.ndarray:
    """States of the adapter's; with ``vector`` (CartPole's vector environment), from the
    start gymnasium's reset gives for ``seed`` (a vector reset draws the rows' uniforms)."""
    from abcrl.envs.gym_adapter import GymSimulator

    sim = GymSimulator(env_id, list(constants), vector=vector)
    assert sim.stepping.startswith("vectorised" if vector else "row by row"), sim.stepping
    theta = np.array([list(constants.values())])
    if vector:
        row = GymSimulator(env_id, list(constants), vector=False)
        state = row.reset(theta, np.array([[seed / 2**31]]))
    else:
        state = sim.reset(theta, np.array([[seed / 2**31]]))
    states = [state[0].copy()]
    for a in actions:
        state, _, _ = sim.step(theta, state, np.array([a]), np.zeros((1, 0)))
        states.append(state[0].copy())
    return np.array(states)


def _cartpole_derive(env) -> None:  # as CartPoleEnv.__init__ derives them
    env.total_mass = env.masspole + env.masscart
    env.polemass_length = env.masspole * env.length


@pytest.mark.parametrize(
    ("env_id", "constants", "derive"),
    [
        ("CartPole-v1", {"masscart": 3.0}, _cartpole_derive),
        ("CartPole-v1", {"masspole": 0.5}, _cartpole_derive),
        ("CartPole-v1", {"length": 1.5, "masspole": 0.2}, _cartpole_derive),
        ("Acrobot-v1", {"LINK_MASS_1": 2.0, "LINK_LENGTH_1": 1.4}, lambda env: None),
    ],
)
def test_the_adapter_steps_as_gymnasium_itself_does_at_non_default_constants(
    env_id, constants, derive
):
    """Derived constants follow θ: CartPole's total_mass and polemass_length are derived
    from θ as its constructor derives them (with setattr alone they stayed at the defaults)."""
    actions = np.random.default_rng(0).integers(2, size=12)
    theirs = gym_trajectory(env_id, constants, derive, 7, actions)
    for vector in (False, True) if env_id == "CartPole-v1" else (False,):
        ours = adapter_trajectory(env_id, constants, 7, actions, vector)
        assert ours.shape == theirs.shape
        np.testing.assert_array_equal(ours, theirs)


def test_the_state_is_unwrapped_state_not_the_observation():
    """Acrobot: a 4-D state (angles, velocities) under a 6-D observation; its bounds,
    which the observation cannot give, are measured from the environment."""
    from abcrl.envs.gym_adapter import GymSimulator

    sim = GymSimulator("Acrobot-v1", ["LINK_MASS_1"])
    assert sim.state_dim == 4
    low, high = sim.state_bounds(np.array([1.0]))
    assert np.all(low < -2.5) and np.all(high > 2.5) and np.all(np.isfinite(low + high))
    assert sim.config()["low"] == low.tolist()  # other processes use these, not their own


def test_a_job_file_may_declare_derived_constants_as_arithmetic(tmp_path):
    from abcrl.envs.gym_adapter import GymSimulator

    with pytest.raises(ValueError, match=r"theta_star has 2 values for the 1 params \(length\)"):
        GymSimulator("CartPole-v1", ["length"], theta_star=[0.5, 1.0])  # it was a zip() error
    with pytest.raises(ValueError, match="params names 'length' twice"):
        GymSimulator("CartPole-v1", ["length", "length"])  # it was "changes nothing"
    found = GymSimulator("CartPole-v1", ["masscart", "masspole"]).derived()  # by its __init__
    assert found == {"masscart": ["total_mass"], "masspole": ["polemass_length", "total_mass"]}
    sim = GymSimulator("CartPole-v1", ["masscart"], derive={"total_mass": "masscart + 2 * 0.05"})
    assert sim._instance(np.array([3.0])).total_mass == pytest.approx(3.1)
    bad = 'params = ["length"]\nderive = { x = "__import__(1)" }'
    job = JOB.read_text().replace('params = ["length"]', bad)
    (tmp_path / "job.toml").write_text(job)
    proc = abcrl("solve", str(tmp_path / "job.toml"))
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1, proc.stderr


ACROBOT = """simulator = "gymnasium:Acrobot-v1"
n_dat = 10
[gymnasium]
params = ["PARAM"]
[statistic]
name = "utility"
n_trj = 4
[abc]
n_sam = 16
[lspi]
n_rol = 100
select_episodes = 0
[evaluation]
episodes = 4
horizon = 200
"""


def test_acrobot_runs_and_a_constant_its_step_never_reads_is_refused(tmp_path):
    job = tmp_path / "acrobot.toml"
    job.write_text(ACROBOT.replace("PARAM", "LINK_LENGTH_2"))
    proc = abcrl("solve", str(job))
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1, proc.stderr
    assert "θ component 'LINK_LENGTH_2' changes nothing" in proc.stderr
    job.write_text(ACROBOT.replace("PARAM", "LINK_MASS_2"))
    proc = abcrl("solve", str(job), "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert len(out["policy"]["basis"]["low"]) == 4  # the state's 4 dimensions


def test_data_check_reads_a_gymnasium_log_without_a_job_file(tmp_path):
    """A log's checks need the state and actions, not θ: no [gymnasium] table needed."""
    import gymnasium

    env = gymnasium.make("CartPole-v1").unwrapped
    env.reset(seed=3)
    states, actions, rewards, term = [list(map(float, env.state))], [], [], False
    while not term:
        _, r, term, _, _ = env.step(len(actions) % 2)
        states.append(list(map(float, env.state)))
        actions.append(len(actions) % 2)
        rewards.append(float(r))
    episode = {"states": states, "actions": actions, "rewards": rewards, "terminal": True}
    (tmp_path / "log.jsonl").write_text(json.dumps(episode) + "\n")
    proc = abcrl("data", "check", str(tmp_path / "log.jsonl"), "--env", "gymnasium:CartPole-v1")
    assert proc.returncode == 0, proc.stderr
    assert "1 episodes of gymnasium:CartPole-v1 (1 ended in the environment)" in proc.stdout


def test_mountaincar_v0_with_utility_is_said_not_to_discriminate(tmp_path):
    """Its random episodes never reach the goal: every utility is the same, and the
    answer (ticket 0 wins) is a prior draw. The result says so, and the terminal too."""
    job = tmp_path / "mcv0.toml"
    job.write_text(
        'simulator = "gymnasium:MountainCar-v0"\nn_dat = 5\n[gymnasium]\nparams = ["force"]\n'
        '[statistic]\nname = "utility"\nn_trj = 5\n[abc]\nn_sam = 20\n'
        "[lspi]\nn_rol = 20\nselect_episodes = 0\n[evaluation]\nepisodes = 2\nhorizon = 50\n"
    )
    proc = abcrl("solve", str(job), "--json")
    assert proc.returncode == 0, proc.stderr
    d = json.loads(proc.stdout)["diagnostics"]
    assert not d["discriminates"]
    assert "does not discriminate" in d["warnings"][0]
    assert "warning: the statistic does not discriminate" in proc.stderr


def test_without_gymnasium_a_gymnasium_job_says_how_to_get_it_in_one_line(tmp_path):
    shadow = tmp_path / "gymnasium"
    shadow.mkdir()
    (shadow / "__init__.py").write_text("raise ImportError('No module named gymnasium')\n")
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    for command in ("solve", "run"):
        proc = subprocess.run([*ABCRL, command, str(JOB)], capture_output=True, text=True,
                              timeout=120, env=env)  # fmt: skip
        assert proc.returncode == 2, proc.stderr
        assert proc.stderr.count("\n") == 1 and "pip install 'abcrl[gym]'" in proc.stderr


def test_a_gymnasium_id_naming_a_module_is_refused_before_anything_is_imported(tmp_path):
    """gymnasium imports MODULE for "MODULE:Env-v0": through an id, a job could have any
    module imported on every worker that allows gymnasium."""
    import sys

    from abcrl import envs

    (tmp_path / "evilmod.py").write_text(f"open({str(tmp_path / 'imported')!r}, 'w')\n")
    sys.path.insert(0, str(tmp_path))
    try:
        config = {"params": ["length"]}
        with pytest.raises(ValueError, match=r"a gymnasium id is .* without ':'"):
            envs.make("gymnasium:evilmod:CartPole-v1", envs.Allow(("gymnasium",)), config)
    finally:
        sys.path.remove(str(tmp_path))
    assert "evilmod" not in sys.modules and not (tmp_path / "imported").exists()


def test_a_nan_reward_from_a_gymnasium_environment_is_refused_not_zeroed():
    """The adapter passed NaN rewards on as 0: the job ran, every value 0.000."""
    import gymnasium
    from gymnasium.envs.classic_control.cartpole import CartPoleEnv

    from abcrl.envs.contract import ContractError, check
    from abcrl.envs.gym_adapter import GymSimulator

    class NanReward(CartPoleEnv):
        def step(self, action):
            obs, _, term, trunc, info = super().step(action)
            return obs, float("nan"), term, trunc, info

    gymnasium.register("AbcrlNanReward-v0", entry_point=NanReward)
    with pytest.raises(ContractError, match=r"\.step returned non-finite rewards \[nan\]"):
        check(GymSimulator("AbcrlNanReward-v0", ["length"]))


def test_actions_of_a_discrete_space_not_starting_at_0_are_the_environments():
    """Discrete(3, start=-1): the adapter stepped the environment with 0, 1, 2, so an
    environment that does not check its actions answered for actions it does not have,
    and every value of the job was of another environment. abcrl's action a is now the
    environment's start + a; spaces it cannot use are named in the refusal."""
    import gymnasium
    from gymnasium import spaces

    from abcrl.envs.gym_adapter import GymSimulator

    class Shifted(gymnasium.Env):
        def __init__(self):
            self.drift, self.state = 0.0, None
            self.action_space = spaces.Discrete(3, start=-1)
            self.observation_space = spaces.Box(-5.0, 5.0, (1,), dtype=np.float64)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.state = np.array([0.0])
            return self.state.copy(), {}

        def step(self, action):
            self.state = self.state + int(action) + self.drift  # the action is the push
            return self.state.copy(), -1.0, False, False, {}

    gymnasium.register("abcrl-test/Shifted-v0", entry_point=Shifted)
    sim = GymSimulator("abcrl-test/Shifted-v0", ["drift"], low=[-5.0], high=[5.0])
    theta, state = np.zeros((3, 1)), np.zeros((3, 1))
    nxt, _, _ = sim.step(theta, state, np.array([0, 1, 2]), np.zeros((3, 0)))
    assert nxt[:, 0].tolist() == [-1.0, 0.0, 1.0]

    class Continuous(Shifted):
        def __init__(self):
            super().__init__()
            self.action_space = spaces.Box(-2.0, 2.0, (1,))

    gymnasium.register("abcrl-test/Continuous-v0", entry_point=Continuous)
    with pytest.raises(ValueError, match=r"needs a Discrete action space, got Box\(-2\.0, 2\.0"):
        GymSimulator("abcrl-test/Continuous-v0", ["drift"])


CARTPOLE = {"low": [-2.4, -3.0, -0.21, -3.5], "high": [2.4, 3.0, 0.21, 3.5]}


def test_cartpole_steps_through_its_vector_environment_row_for_row():
    """Vectorised (gymnasium's CartPoleVectorEnv, θ one value per row): each row's start
    is its own uniforms' (−0.05 + 0.1 u), and each row steps in its own θ exactly as it
    does alone and as the one-copy environment steps it."""
    from abcrl.envs.gym_adapter import GymSimulator

    sim = GymSimulator("CartPole-v1", ["length", "masspole"], **CARTPOLE)
    rows = GymSimulator("CartPole-v1", ["length", "masspole"], vector=False, **CARTPOLE)
    assert sim.stepping.endswith("cartpole:CartPoleVectorEnv"), sim.stepping
    assert (sim.reset_uniforms, rows.reset_uniforms) == (4, 1)
    assert sim.config()["vector"] is True and rows.config()["vector"] is False
    rng = np.random.default_rng(3)
    theta = np.column_stack([rng.uniform(0.25, 1.5, 9), rng.uniform(0.05, 0.5, 9)])
    u = rng.random((9, 4))
    start = sim.reset(theta, u)
    np.testing.assert_array_equal(start, -0.05 + 0.1 * u)
    np.testing.assert_array_equal(sim.reset(theta[4:5], u[4:5]), start[4:5])
    state = start
    for _ in range(30):
        action = rng.integers(2, size=9)
        nxt, reward, term = sim.step(theta, state, action, np.zeros((9, 0)))
        want = rows.step(theta, state, action, np.zeros((9, 0)))
        alone = sim.step(theta[2:3], state[2:3], action[2:3], np.zeros((1, 0)))
        for got, expected in zip((nxt, reward, term), want, strict=True):
            np.testing.assert_array_equal(got, expected)
        np.testing.assert_array_equal(alone[0], nxt[2:3])
        state = nxt


def test_an_environment_that_cannot_step_rows_vectorised_is_stepped_row_by_row():
    """The vector path is used only where it was seen to give the environment's own steps:
    a vector class whose steps differ from its one-copy class's, or a θ its constructor
    cannot take as arrays, falls back to row by row (saying why); ``vector = true`` then
    refuses."""
    import gymnasium
    from gymnasium.envs.classic_control.cartpole import CartPoleEnv, CartPoleVectorEnv

    from abcrl.envs.gym_adapter import GymSimulator

    class Stiff(CartPoleVectorEnv):  # a vector version whose cart moves otherwise
        def step(self, action):
            out = super().step(action)
            self.state[1] *= 1.001
            return out

    gymnasium.register("abcrl-test/StiffCartPole-v0", entry_point=CartPoleEnv,
                       vector_entry_point=Stiff)  # fmt: skip
    sim = GymSimulator("abcrl-test/StiffCartPole-v0", ["length"], **CARTPOLE)
    assert sim.stepping.startswith("row by row: its step at θ = ["), sim.stepping
    assert "the environment itself gives" in sim.stepping
    with pytest.raises(ValueError, match="vector = true, but its vector environment cannot"):
        GymSimulator("abcrl-test/StiffCartPole-v0", ["length"], vector=True, **CARTPOLE)
    cut = GymSimulator("CartPole-v1", ["x_threshold"], **CARTPOLE)
    assert cut.stepping.startswith("row by row: its constructor fails on per-row θ")
    assert GymSimulator("Acrobot-v1", ["LINK_MASS_2"]).stepping == (
        "row by row: it has no vector entry point"
    )


def test_a_job_file_may_turn_the_vector_environment_off(tmp_path):
    job = JOB.read_text().replace('params = ["length"]', 'params = ["length"]\nvector = 1')
    (tmp_path / "job.toml").write_text(job)
    proc = abcrl("envs", "--check", "gymnasium:CartPole-v1", str(tmp_path / "job.toml"))
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert "vector" in proc.stderr and "true or false" in proc.stderr
    (tmp_path / "job.toml").write_text(job.replace("vector = 1", "vector = false"))
    proc = abcrl("envs", "--check", "gymnasium:CartPole-v1", str(tmp_path / "job.toml"))
    assert proc.returncode == 0, proc.stderr
    assert "row by row" in proc.stdout


def test_the_vector_path_holds_against_reused_buffers_blow_ups_and_non_booleans():
    """Found by attacking it: a cached vector instance read a caller's θ buffer refilled
    since; a θ* whose states overflow was judged 'steps differ'; vector = 0 meant auto."""
    from abcrl.envs.gym_adapter import GymSimulator

    sim = GymSimulator("CartPole-v1", ["length"], **CARTPOLE)
    rows = GymSimulator("CartPole-v1", ["length"], vector=False, **CARTPOLE)
    state, action = np.tile([0.0, 0.1, 0.05, -0.1], (3, 1)), np.array([0, 1, 0])
    theta = np.asfortranarray([[0.3], [0.4], [0.5]])
    sim.step(theta, state, action, None)
    theta[:] = 0.7  # the same buffer, new values
    np.testing.assert_array_equal(sim.step(theta, state, action, None)[0],
                                  rows.step(theta, state, action, None)[0])  # fmt: skip
    again = np.asfortranarray([[0.3], [0.4], [0.5]])  # the first key: its cached instance
    np.testing.assert_array_equal(sim.step(again, state, action, None)[0],
                                  rows.step(again, state, action, None)[0])  # fmt: skip
    blows_up = GymSimulator("CartPole-v1", ["masscart"], theta_star=[-0.1], **CARTPOLE)
    assert blows_up.stepping.startswith("vectorised"), blows_up.stepping
    for bad in (0, "no"):
        with pytest.raises(ValueError, match=r"vector = .*: must be true or false"):
            GymSimulator("CartPole-v1", ["length"], vector=bad, **CARTPOLE)
