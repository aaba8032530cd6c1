"""The features statistic: discounted feature expectations, weighted by a pilot.

See docs/algorithm.md#features.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from cluster import Cluster, same_answer

from abcrl import envs
from abcrl.basis import RBFBasis
from abcrl.net.jobspec import job_from_wire, job_to_wire
from abcrl.net.messages import ProtocolError, decode, encode
from abcrl.policies import RandomPolicy
from abcrl.rollout import simulate
from abcrl.sequential import SolveSettings, observe, ticket_job
from abcrl.statistics import FeatureSummary, feature_expectations, summary_weights
from abcrl.tickets import EarlyRejection, compute_tickets

ABCRL = [sys.executable, "-m", "abcrl"]
JOB = ["--env", "pendulum", "--ndat", "30", "--statistic", "features", "--epsilon", "2"]
JOB += ["--nsam", "200", "--nrol", "200", "--eval-episodes", "20", "--seed", "4"]


@pytest.mark.parametrize("env, stride", [("pendulum", 1), ("mountain-car", 1),
                                         ("pendulum", 2), ("mountain-car", 3)])  # fmt: skip
def test_the_rollout_accumulates_what_the_recorded_states_give(env, stride):
    sim = envs.make(env)
    star = sim.theta_star_array()
    basis = RBFBasis(*sim.state_bounds(star), 4)
    theta = np.tile(star, (120, 1))
    kw = {"horizon": 459, "gamma": 0.99}
    rngs = [np.random.default_rng(k) for k in range(4)]
    recorded = simulate(sim, theta, RandomPolicy(3), rngs, record=True, **kw)
    rngs = [np.random.default_rng(k) for k in range(4)]
    summed = simulate(sim, theta, RandomPolicy(3), rngs, features=basis.features,
                      feature_stride=stride, **kw)  # fmt: skip
    expected = feature_expectations(recorded.transitions, 120, basis, 0.99, stride)
    np.testing.assert_allclose(summed.feature_sums, expected, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(summed.utility, recorded.utility)
    # ψ_0 = 1: its sum is 1 − γ^(m⌈length/m⌉), the discount mass of the strides begun
    begun = stride * np.ceil(summed.length / stride)
    np.testing.assert_allclose(summed.feature_sums[:, 0], 1 - 0.99**begun)
    assert stride == 1 or not np.allclose(begun, summed.length)  # strides cut episodes


def test_a_logs_feature_sums_are_the_same_made_in_pieces(monkeypatch):
    """The observed episodes' sums are made a piece of rows at a time (a whole log's
    features at once held 50 MB for Fig. 3): the same bits for any piece size."""
    import abcrl.statistics

    sim = envs.make("mountain-car")
    basis = RBFBasis(*sim.state_bounds(sim.theta_star_array()), 4)
    theta = np.tile(sim.theta_star_array(), (40, 1))
    rngs = [np.random.default_rng(k) for k in range(4)]
    tr = simulate(sim, theta, RandomPolicy(3), rngs, record=True, horizon=459,
                  gamma=0.99).transitions  # fmt: skip
    whole = feature_expectations(tr, 40, basis, 0.99)
    monkeypatch.setattr(abcrl.statistics, "FEATURE_ROWS", 1000)
    assert len(tr) > 5000
    assert np.array_equal(feature_expectations(tr, 40, basis, 0.99), whole)


def test_the_distance_is_the_weighted_norm_and_unmoved_coordinates_drop_out():
    basis = RBFBasis([0.0], [1.0], 1)  # [1, ψ]: with the utility, 3 coordinates
    pilot = np.array([[1.0, 0.5, 0.2], [3.0, 0.5, 0.4]])  # the constant feature never moves
    weights = summary_weights(pilot)
    np.testing.assert_allclose(weights, [1.0, 0.0, 10.0])
    summary = FeatureSummary(basis, [2.0, 0.5, 0.3], weights)
    got = summary.distance(np.array([[2.0, 9.0, 0.3], [5.0, 0.5, 0.7]]))
    np.testing.assert_allclose(got, [0.0, 5.0])  # √(3² + 4²)
    with pytest.raises(ValueError, match=r"weights in \[0, 1e\+100\]"):
        FeatureSummary(basis, [2.0, 0.5, 0.3], [1.0, -1.0, 0.0])


def _job(**changes):
    sim = envs.make("pendulum")
    settings = replace(SolveSettings(n_dat=20, seed=3, statistic="features", n_trj=10), **changes)
    data = observe(sim, 20, 3, horizon=settings.horizon, gamma=settings.gamma)
    return ticket_job(sim, data, settings)


def test_tickets_give_the_same_distances_whatever_the_block_split():
    job = _job()
    assert job.early_rejection is not None  # the reference engine bounds ψ sums too
    whole = compute_tickets(job, 0, 60)
    parts = [compute_tickets(job, 0, 23), compute_tickets(job, 23, 60)]
    np.testing.assert_array_equal(whole.distance, np.concatenate([p.distance for p in parts]))
    np.testing.assert_array_equal(whole.theta, np.concatenate([p.theta for p in parts]))
    np.testing.assert_array_equal(whole.complete, np.concatenate([p.complete for p in parts]))
    assert np.all(whole.distance >= 0) and 0 < whole.complete.mean() < 1


def test_the_job_travels_the_wire_and_comes_back_the_same():
    job = _job(feature_stride=3)
    _, spec = decode(encode("job_spec", job_to_wire("job-1", job)), "job_spec")
    again = job_from_wire(spec)
    np.testing.assert_array_equal(again.features.weights, job.features.weights)
    assert again.features.stride == 3
    np.testing.assert_array_equal(compute_tickets(again, 0, 8).distance,
                                  compute_tickets(job, 0, 8).distance)  # fmt: skip
    bad = job_to_wire("job-1", job)
    bad["features"]["weights"]["data"] = np.full(18, np.nan).astype("<f8").tobytes()
    with pytest.raises(ProtocolError, match=r"features\.weights: non-finite values"):
        decode(encode_unchecked(bad), "job_spec")


def encode_unchecked(body: dict) -> bytes:
    from abcrl.net.codec import pack

    return pack("job_spec", body)


def test_the_features_statistic_refuses_what_it_cannot_do():
    job = _job()
    ends = _job(statistic="ends")
    assert ends.early_rejection is None  # the bounds do not cover the ends coordinates
    with pytest.raises(ValueError, match="early rejection with a feature summary needs the feat"):
        replace(ends, early_rejection=EarlyRejection(0.01, 100))
    with pytest.raises(ValueError, match="need a feature summary; none other"):
        replace(job, features=None)
    with pytest.raises(ValueError, match="drop --geometric"):
        SolveSettings(statistic="features", geometric=True)
    proc = subprocess.run([*ABCRL, "solve", *JOB, "--geometric"], capture_output=True,
                          text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 2 and "drop --geometric" in proc.stderr
    for flags, says in [
        (["--feature-stride", "0"],
         "--feature-stride: must be \"auto\" or an integer in 1 … 1000, got '0'"),
        (["--feature-stride", "1001"], '--feature-stride: must be "auto" or an integer in 1 … 1'),
        (["--feature-stride", "fast"], "or an integer in 1 … 1000, got 'fast'"),
        (["--statistic", "utility", "--feature-stride", "2"],
         "applies to the features and ends statistics only: with statistic utility it would "
         "do nothing, so leave it out"),
        (["--statistic", "hoeffding", "--feature-stride", "1"],  # 1 is no longer the default
         "feature_stride = 1 (--feature-stride, statistic.feature_stride) applies to the"),
    ]:
        proc = subprocess.run([*ABCRL, "solve", *JOB, *flags], capture_output=True, text=True,
                              timeout=60)  # fmt: skip
        assert proc.returncode == 2 and says in proc.stderr, proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1


def test_a_features_job_on_two_samplers_answers_as_solve(tmp_path):
    job = [*JOB, "--feature-stride", "3"]  # the stride travels with the job
    solved = subprocess.run([*ABCRL, "solve", *job, "--json", "--out", str(tmp_path / "s")],
                            capture_output=True, text=True, timeout=300, check=True)  # fmt: skip
    a = json.loads(solved.stdout)
    assert a["statistic"] == "features" and len(a["statistic_features"]["weights"]) == 18
    assert a["statistic_features"]["stride"] == 3
    c = Cluster(tmp_path)
    try:
        c.sampler("s-1")
        c.sampler("s-2")
        c.planner("p-1")
        b = c.run([*job, "--no-journal"]).json(timeout=300)
    finally:
        c.stop()
    same_answer(a, b)
    assert b["statistic_features"] == a["statistic_features"]
    report = subprocess.run([*ABCRL, "report", str(tmp_path / "s"), "--no-plots"],
                            capture_output=True, text=True, timeout=60)  # fmt: skip
    assert report.returncode == 0
    assert "statistic features (ψ every 3 steps, as asked)" in report.stdout


def test_hostile_or_broken_feature_inputs_are_refused_not_fatal():
    with pytest.raises(ValueError, match="finite low < high"):
        RBFBasis([-1e308], [1e308], 4)  # the widths overflow
    basis = RBFBasis([0.0], [1.0], 1)
    with pytest.raises(ValueError, match=r"weights in \[0, 1e\+100\]"):
        FeatureSummary(basis, [0.0, 0.0, 0.0], [1e300, 0.0, 0.0])
    big = FeatureSummary(basis, [1e100, 0.0, 0.0], [1e100, 1e100, 1e100])
    assert np.all(np.isfinite(big.distance(np.array([[-1e100, 1.0, 1.0]]))))


def test_passes_are_held_to_the_feature_cell_limit_and_give_the_same_tickets(monkeypatch):
    from abcrl.services.sampler import passes as worker

    job = _job()
    monkeypatch.setattr(worker, "MAX_FEATURE_CELLS", 18 * 10 * 3)  # three tickets a pass
    calls = []
    real = worker.compute_tickets

    def counted(j, a, b):
        calls.append(b - a)
        return real(j, a, b)

    monkeypatch.setattr(worker, "compute_tickets", counted)
    got = worker.compute_in_passes(job, 0, 10, pass_seconds=1e9)
    assert calls == [1, 3, 3, 3]  # one ticket to learn the pace, then at the cell limit
    np.testing.assert_array_equal(got.distance, compute_tickets(job, 0, 10).distance)


def test_a_sampler_refuses_a_job_whose_simulator_gives_nan_and_lives_on(tmp_path, monkeypatch):
    """``abcrl run`` refuses the simulator up front (the contract check); a client that
    does not check (here the coordinator API itself) gets the samplers' refusal."""
    import logging
    from pathlib import Path

    from plugins.drift import BrokenWalk

    from abcrl.net.session import client_config, open_session
    from abcrl.rejection import AbcSettings
    from abcrl.sequential import SolveSettings
    from abcrl.services.coordinator.api import solve_on_cluster
    from abcrl.services.coordinator.errors import JobRefused

    monkeypatch.setenv("PYTHONPATH", str(Path(__file__).resolve().parent))
    c = Cluster(tmp_path)
    try:
        sampler = c.sampler("s-1", "--allow", "plugins")
        c.planner("p-1", "--allow", "plugins")
        job = ["--env", "plugins.drift:BrokenWalk", "--ndat", "10", "--statistic", "utility"]
        run = c.run([*job, "--nsam", "50", "--no-journal", "--timeout", "20"])
        assert run.finish(timeout=120) == 2
        assert "broken-walk.step returned non-finite rewards [nan]" in run.lines[-1]
        settings = SolveSettings(n_dat=10, statistic="utility", abc=AbcSettings(n_sam=50))
        conf = client_config([c.endpoint], config_file=None, lease_ms=None)
        with open_session(conf, c.endpoint) as session, pytest.raises(JobRefused) as refused:
            solve_on_cluster(session, BrokenWalk(), settings, logging.getLogger("t"), timeout=20)
        assert "gave non-finite distances" in str(refused.value)
        assert sampler.p.poll() is None  # still serving
        job[1] = "plugins.drift:DriftWalk"
        ok = c.run([*job, "--nsam", "50", "--nrol", "50", "--eval-episodes", "5", "--no-journal"])
        assert ok.json(timeout=120)["tickets_simulated"] > 0
    finally:
        c.stop()
