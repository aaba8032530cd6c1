"""``--feature-stride auto``: the log chooses ψ's stride (docs/algorithm.md#features)."""

from __future__ import annotations

import json
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from abcrl import envs
from abcrl.auto_stride import (
    AUTO,
    AUTO_MIN_EPISODES,
    AUTO_STRIDE_NOISE,
    choose_stride,
    stride_noise,
)
from abcrl.basis import RBFBasis
from abcrl.sequential import SolveSettings, observe, prior_basis, ticket_job
from abcrl.statistics import feature_expectations

ABCRL = [sys.executable, "-m", "abcrl"]


def _log(states: np.ndarray) -> SimpleNamespace:
    """Transitions of episodes (rows of ``states``, (episodes, steps, D)) in step order."""
    n, steps, dim = states.shape
    return SimpleNamespace(state=states.reshape(-1, dim), episode=np.repeat(np.arange(n), steps))


def test_smooth_episodes_get_a_long_stride_and_jumpy_ones_every_step():
    basis = RBFBasis(np.array([0.0]), np.array([1.0]), 4)
    rng = np.random.default_rng(0)
    # each episode a slow drift from its own start: skipping steps loses almost nothing
    drift = rng.uniform(0, 1, (40, 1, 1)) + np.linspace(0, 0.05, 200)[None, :, None]
    m, _, noise = choose_stride(_log(drift), 40, basis, 0.99, np.zeros(40, int))
    assert m == 16 and max(noise.values()) <= AUTO_STRIDE_NOISE
    # a new uniform state at every step: any stride throws information away
    jumpy = rng.uniform(0, 1, (40, 200, 1))
    m, _, noise = choose_stride(_log(jumpy), 40, basis, 0.99, np.zeros(40, int))
    assert m == 1 and noise[2] > AUTO_STRIDE_NOISE
    assert list(noise) == [2]  # the first stride too noisy ends the search


def test_the_chosen_sums_are_feature_expectations_bits_at_that_stride():
    sim = envs.make("mountain-car")
    settings = SolveSettings(n_dat=30, seed=1)
    data = observe(sim, 30, 1, horizon=settings.horizon, gamma=settings.gamma)
    basis = prior_basis(sim, sim.default_prior(), settings)
    m, sums, _ = choose_stride(data.transitions, 30, basis, 0.99, np.zeros(30, int))
    assert m == 4  # what docs/algorithm.md says mountain car's random episodes get
    expected = feature_expectations(data.transitions, 30, basis, 0.99, m)
    assert sums.tobytes() == expected.tobytes()


def test_the_noise_is_measured_within_each_policy():
    every = np.array([[0.0], [0.2], [10.0], [10.2]])
    strided = every + np.array([[0.01], [-0.01], [0.01], [-0.01]])
    # within each policy the sums spread by 0.02 (variance over 2 degrees of freedom)
    assert stride_noise(every, strided, np.array([0, 0, 1, 1])) == pytest.approx(1e-4 / 0.02)
    # pooled as one policy, the policies' difference would hide the noise
    assert stride_noise(every, strided, np.zeros(4, int)) < 1e-5
    assert stride_noise(every[:2], strided[:2], np.array([0, 1])) == float("inf")


def test_a_job_carries_the_stride_its_log_chose():
    sim = envs.make("pendulum")
    settings = SolveSettings(n_dat=20, seed=2)
    assert settings.feature_stride == AUTO
    data = observe(sim, 20, 2, horizon=settings.horizon, gamma=settings.gamma)
    assert ticket_job(sim, data, settings).features.stride == 1  # ~9-step episodes
    fixed = ticket_job(sim, data, SolveSettings(n_dat=20, seed=2, feature_stride=3))
    assert fixed.features.stride == 3


def test_solve_says_the_stride_it_chose(tmp_path):
    job = ["--env", "mountain-car", "--ndat", "10", "--epsilon", "2", "--nsam", "100",
           "--nrol", "50", "--eval-episodes", "5", "--engine", "fast"]  # fmt: skip
    proc = subprocess.run([*ABCRL, "solve", *job], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    line = next(x for x in proc.stdout.splitlines() if x.startswith("  statistic "))
    assert line.startswith("  statistic                features (ψ every 4 steps, auto: noise ")
    assert line.endswith(" (limit 5 %))") and "% at 8" in line  # why: 8 was the first too noisy
    toml = tmp_path / "job.toml"
    toml.write_text('simulator = "mountain-car"\nn_dat = 10\n[statistic]\nfeature_stride = "auto"\n'
                    '[abc]\nepsilon = 2.0\nn_sam = 100\n[lspi]\nn_rol = 50\n'
                    '[evaluation]\nepisodes = 5\n')  # fmt: skip
    proc = subprocess.run([*ABCRL, "solve", str(toml), "--json"], capture_output=True,
                          text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["settings"]["feature_stride"] == AUTO
    assert result["statistic_features"]["stride"] == 4
    noise = result["statistic_features"]["stride_noise"]
    assert list(noise) == ["2", "4", "8"] and noise["4"] <= AUTO_STRIDE_NOISE < noise["8"]
    toml.write_text('simulator = "mountain-car"\n[statistic]\nfeature_stride = "every"\n')
    proc = subprocess.run([*ABCRL, "solve", str(toml)], capture_output=True, text=True,
                          timeout=60)  # fmt: skip
    assert proc.returncode == 2 and '"auto" or an integer in 1 … 1000' in proc.stderr
    assert "'every'" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_a_log_too_small_to_measure_the_noise_keeps_every_step():
    basis = RBFBasis(np.array([0.0]), np.array([1.0]), 4)
    n = AUTO_MIN_EPISODES - 1  # smooth episodes that 10 of would give m = 16
    drift = np.linspace(0, 1, n)[:, None, None] + np.linspace(0, 0.05, 200)[None, :, None]
    m, sums, noise = choose_stride(_log(drift), n, basis, 0.99, np.zeros(n, int))
    assert m == 1 and noise == {}
    assert sums.tobytes() == feature_expectations(_log(drift), n, basis, 0.99, 1).tobytes()


def test_settings_from_before_auto_read_as_they_ran():
    """A result or journal from before ``auto``: no stride meant ψ at every step, and
    utility's 1 (its old default, which did nothing) reads as auto."""
    features = SolveSettings(statistic="features", feature_stride=4).to_dict()
    del features["feature_stride"]
    assert SolveSettings.from_dict(features).feature_stride == 1
    utility = {**SolveSettings(statistic="utility").to_dict(), "feature_stride": 1}
    assert SolveSettings.from_dict(utility).feature_stride == AUTO
    with pytest.raises(ValueError, match="applies to the features and ends statistics only"):
        SolveSettings.from_dict({**utility, "feature_stride": 4})
    first_auto = {**SolveSettings().to_dict(), "feature_stride": 0}  # auto's code for a day
    assert SolveSettings.from_dict(first_auto).feature_stride == AUTO


def test_auto_is_written_as_users_write_it():
    """``--json``, results and journals say "auto", the word flags and job files take."""
    assert AUTO == "auto" and SolveSettings().to_dict()["feature_stride"] == "auto"
    with pytest.raises(ValueError, match=r'feature_stride must be "auto" or an integer in 1'):
        SolveSettings(feature_stride=0)


def test_resume_says_auto_not_its_code():
    from argparse import Namespace

    from abcrl.cli.jobs import resume_conflict

    line = resume_conflict(Namespace(resume="job-1", feature_stride=4), SolveSettings())
    assert line.startswith("--feature-stride 4 differs from job job-1's journaled setting "
                           "(feature_stride = 'auto')")  # fmt: skip
    fixed = SolveSettings(feature_stride=8)
    line = resume_conflict(Namespace(resume="job-1", feature_stride=AUTO), fixed)
    assert line.startswith("--feature-stride auto differs from job job-1's journaled setting "
                           "(feature_stride = 8)")  # fmt: skip


def test_an_experiments_stride_applies_to_its_features_and_ends_runs():
    from abcrl.experiments.offline import run_settings

    options = {"feature_stride": 1}  # `abcrl experiment offline --feature-stride 1`
    assert run_settings("features", 10, 0, options).feature_stride == 1
    assert run_settings("ends", 10, 0, options).feature_stride == 1
    assert run_settings("utility", 10, 0, options).feature_stride == AUTO  # not refused
    assert run_settings("features", 10, 0, {}).feature_stride == AUTO


def test_a_stride_is_auto_or_an_integer_numpys_too():
    from abcrl.auto_stride import stride_setting
    from abcrl.checks import BadValue

    assert stride_setting("auto") == AUTO and stride_setting(np.int64(8)) == 8
    for bad in ("AUTO", "4", 4.0, True, 0, 1001, None):
        with pytest.raises(BadValue, match=r'"auto" or an integer in 1 … 1000'):
            stride_setting(bad)
