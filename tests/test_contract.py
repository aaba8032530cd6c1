"""The simulator contract (abcrl.envs.contract): a broken simulator is refused before any
work, in one line naming the method and the value, by ``abcrl envs --check`` and by jobs."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
from cluster import ABCRL
from plugins import broken

from abcrl import envs
from abcrl.envs.contract import ContractError, check

TESTS = Path(__file__).resolve().parent

BROKEN = [
    (broken.WrongStateShape, r"wrong-state-shape\.reset returned start states of shape \(16, 3\)"),
    (broken.NanReward, r"nan-reward\.step returned non-finite rewards \[nan\]"),
    (broken.RewardOutOfRange, r"reward-out-of-range\.step returned reward -4.* outside"),
    (broken.NotDeterministic, r"not-deterministic\.step is not deterministic"),
    (broken.Raises, r"raises\.step raised KeyError: 'velocity' \(at .*broken\.py:\d+\)"),
    (broken.ShortThetaStar, r"ShortThetaStar\.theta_star has 5 values for the 6 param_names"),
    (broken.SysExit, r"sys-exit\.reset raised SystemExit: 0 \(at "),
    (broken.MutatesTheta, r"mutates-theta\.step changed its θ argument"),
    (broken.BadBounds, r"bad-bounds\.state_bounds returned low bounds of shape \(16, 1\)"),
    (broken.StringRewardRange, r"StringRewardRange\.reward_range is \('0', '1'\)"),
    (broken.UnusedParameter, r"θ component 'colour' changes nothing: .*colour = 0\.5"),
]


@pytest.mark.parametrize(("cls", "message"), BROKEN, ids=[c.__name__ for c, _ in BROKEN])
def test_each_broken_simulator_is_refused_in_one_line_naming_what_broke(cls, message):
    with pytest.raises(ContractError, match=message) as err:
        check(cls())
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("name", ["mountain-car", "pendulum"])
def test_the_built_ins_keep_the_contract_and_every_component_matters(name):
    sim = envs.make(name)
    done = check(sim)
    assert list(done.values) == list(sim.param_names)


def test_a_component_that_matters_only_part_of_its_prior_passes():
    """Sensitivity asks for a change *somewhere* in the prior, not everywhere."""

    class Threshold(envs.Pendulum):
        name = "threshold"

        def step(self, theta, state, action, u):
            nxt, r, term = super().step(theta, state, action, u)
            return nxt, np.where(theta[:, 0] > 2.9, r * 0.5, r), term

    check(Threshold())


def abcrl(*args: str, **kw) -> subprocess.CompletedProcess:
    env = {"PYTHONPATH": str(TESTS), "PATH": "/usr/bin:/bin"}
    return subprocess.run(
        [*ABCRL, *args], capture_output=True, text=True, timeout=120, env=env, **kw
    )


def test_envs_check_passes_a_good_simulator_and_lists_what_it_tried():
    out = abcrl("envs", "--check", "pendulum")
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("pendulum: the contract holds on 16 prior draws")
    assert "  dt: changes the dynamics (tried " in out.stdout


def test_a_job_with_a_broken_simulator_exits_2_with_one_line_before_any_work(tmp_path):
    for command in (["envs", "--check"], ["solve", "--ndat", "5", "--env"]):
        out = abcrl(*command, "plugins.broken:NanReward", cwd=tmp_path)
        assert out.returncode == 2, out.stderr
        assert out.stderr.count("\n") == 1, out.stderr
        assert "nan-reward.step returned non-finite rewards [nan]" in out.stderr
    assert list(tmp_path.iterdir()) == []


def test_envs_check_refuses_a_job_file_without_check():
    out = abcrl("envs", "some.toml")
    assert out.returncode == 2
    assert out.stderr == "abcrl envs: JOB.toml goes with --check SIMULATOR or --env SIMULATOR\n"
    # a gymnasium simulator is described with its job file's [gymnasium] table (it had none)
    cartpole = Path(__file__).parent / "data" / "cartpole.toml"
    out = abcrl("envs", "--env", "gymnasium:CartPole-v1", str(cartpole))
    assert out.returncode == 0 and "length   θ*=0.5" in out.stdout, out.stderr


def test_a_rare_nan_the_check_misses_is_refused_alike_by_solve_and_run(tmp_path):
    """NaN in a narrow band of m: the contract's 16 rows miss it, ticket 14 meets it.
    ``solve`` refuses the job as every sampler does, naming the ticket and its θ (solve
    accepted a ticket and reported NaN distances without a word)."""
    job = ["--env", "plugins.broken:RareNan", "--ndat", "5", "--statistic", "utility"]
    job += ["--nsam", "200", "--nrol", "50", "--eval-episodes", "5"]
    said = "ticket 14 (θ = 2.63458, 11.7332, 0.532621, 13.6003, 0.00963983, 0.00977285) has"
    solved = abcrl("solve", *job, cwd=tmp_path)
    assert solved.returncode == 2 and said in solved.stderr, solved.stderr
    assert solved.stdout == ""
    ran = abcrl("run", *job, "--samplers", "1", "--no-journal", cwd=tmp_path)
    assert ran.returncode == 2 and "every sampler refused" in ran.stderr and said in ran.stderr


def test_a_simulator_error_the_check_misses_is_one_line_from_solve_and_from_run(tmp_path):
    """solve gave a traceback (the features pilot and the tickets alike); the samplers
    refused the job in one line."""
    job = ["--env", "plugins.broken:RareRaise", "--ndat", "5", "--nsam", "200"]
    job += ["--nrol", "50", "--eval-episodes", "5"]
    for statistic, where in (("utility", "tickets [0, 125) failed"),
                             ("features", "the features pilot (200 prior draws) failed")):
        for command in ("solve", "run"):
            extra = ["--samplers", "1", "--no-journal"] if command == "run" else []
            out = abcrl(command, *job, "--statistic", statistic, *extra, cwd=tmp_path)
            assert out.stderr.count("\n") == 1 and "Traceback" not in out.stderr, out.stderr
            assert "RuntimeError: my model blows up here" in out.stderr
            assert out.returncode == 2, out.stderr  # the job's own simulator: as solve
            if command == "solve" or statistic == "features":  # found before the cluster
                assert where in out.stderr, out.stderr
            else:
                assert "every sampler refused" in out.stderr


def test_a_simulator_that_raises_systemexit_does_not_take_the_sampler_with_it(
    tmp_path, monkeypatch
):
    import logging
    import os

    from cluster import Cluster

    from abcrl.net.session import client_config, open_session
    from abcrl.sequential import SolveSettings
    from abcrl.services.coordinator.api import solve_on_cluster
    from abcrl.services.coordinator.errors import JobRefused

    os.environ["PYTHONPATH"] = str(TESTS)
    c = Cluster(tmp_path)
    try:
        sampler = c.sampler("s-1", "--allow", "plugins")
        c.planner("p-1", "--allow", "plugins")
        conf = client_config([c.endpoint], config_file=None, lease_ms=None)
        settings = SolveSettings(n_dat=5, statistic="utility")
        with open_session(conf, c.endpoint) as session, pytest.raises(JobRefused) as refused:
            solve_on_cluster(session, broken.RareSysExit(), settings, logging.getLogger("t"),
                             timeout=20)  # fmt: skip
        assert "SystemExit" in str(refused.value)
        assert sampler.p.poll() is None
    finally:
        c.stop()


def test_a_simulator_that_never_returns_is_said_to_hang_not_waited_on(monkeypatch):
    import time

    from abcrl.envs import contract

    monkeypatch.setattr(contract, "CALL_SECONDS", 0.5)
    started = time.monotonic()
    with pytest.raises(ContractError, match=r"hangs\.reset did not return within 0\.5 s on 16"):
        check(broken.Hangs())
    assert time.monotonic() - started < 5


def test_envs_check_with_a_job_file_judges_its_prior_as_solve_does(tmp_path):
    """It said the contract holds for a job solve refuses (a prior that can draw noise < 0)."""
    job = tmp_path / "job.toml"
    job.write_text('simulator = "pendulum"\nn_dat = 5\n' + "".join(
        f'[prior.{p}]\ndist = "{d}"\nargs = {{ loc = {loc}, scale = {scale} }}\n'
        for p, d, loc, scale in (("m", "uniform", 0.5, 1), ("M", "uniform", 0.5, 1),
                                 ("l", "uniform", 0.5, 1), ("g", "uniform", 9, 1),
                                 ("noise", "norm", 0.1, 0.01), ("dt", "uniform", 0.05, 0.1))
    ))  # fmt: skip
    out = abcrl("envs", "--check", "pendulum", str(job))
    assert out.returncode == 2, out.stdout
    assert "the prior can draw invalid models of pendulum: it needs noise >= 0" in out.stderr
