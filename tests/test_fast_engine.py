"""The fast engine: its compiled and numpy kernels give the same bits, its physics is the
reference's, its tickets keep the reference's contract (blocks, early rejection), and a
job it cannot run is refused in one line."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from abcrl import envs
from abcrl.basis import RBFBasis
from abcrl.files.datafile import save_history
from abcrl.history import join
from abcrl.kernels import engine
from abcrl.kernels.counter import row_keys, salts, uniforms
from abcrl.kernels.features import accumulate_numpy, basis_grid, exp_neg
from abcrl.kernels.trig import cos, sin_cos
from abcrl.policies import EpsilonGreedyPolicy, LinearGreedyPolicy, RandomPolicy
from abcrl.policy_mix import PolicyMix
from abcrl.rejection import AbcSettings
from abcrl.rollout import episodes_in_model, horizon_for, utility_range
from abcrl.seeding import Purpose, stream
from abcrl.sequential import SolveSettings, observe, ticket_job
from abcrl.statistics import UtilityStatistic
from abcrl.tickets import (
    BULK_HEADS_FROM,
    EarlyRejection,
    LoggedPolicy,
    TicketJob,
    TicketResults,
    compute_tickets,
)

ABCRL = [sys.executable, "-m", "abcrl"]
H = horizon_for(0.99)
needs_numba = pytest.mark.skipif(
    subprocess.run([sys.executable, "-c", "import numba"], capture_output=True).returncode != 0,
    reason="numba is not installed (pip install 'abcrl[fast]')",
)


def fast_job(name: str, *, seed: int = 3, early: EarlyRejection | None = None) -> TicketJob:
    sim = envs.make(name)
    return TicketJob(
        simulator=sim,
        prior=sim.default_prior(),
        logged=(LoggedPolicy(RandomPolicy(3), 100, 7.5 if name == "pendulum" else -80.0, 50),),
        statistic=UtilityStatistic("utility", 0.5, utility_range(sim.reward_range, 0.99, H)),
        n_trj=50,
        horizon=H,
        gamma=0.99,
        seed=seed,
        early_rejection=early,
        engine="fast",
    )


def wide_thetas(name: str, n: int) -> np.ndarray:
    """θ from a prior twice as wide as the default one (ends included): the kernels must
    agree on the models nobody would pick too."""
    sim = envs.make(name)
    star = np.abs(np.asarray(sim.theta_star))
    rng = np.random.default_rng(5)
    theta = np.asarray(sim.theta_star) + rng.uniform(-1, 1, (n, sim.n_params)) * star
    if name == "mountain-car":  # keep the box non-empty and the noise ≥ 0
        theta[:, 0] = np.maximum(theta[:, 0], theta[:, 1] + 0.05)
        theta[:, 2] = np.maximum(theta[:, 2], theta[:, 3] + 0.005)
        theta[:, 6] = np.abs(theta[:, 6])
    else:  # m ≥ 0, M, l > 0, noise ≥ 0, dt ≥ 1e-4
        theta[:, :3] = np.maximum(theta[:, :3], 0.05)
        theta[:, 4] = np.abs(theta[:, 4])
        theta[:, 5] = np.maximum(theta[:, 5], 1e-3)
    return theta


@needs_numba
@pytest.mark.parametrize("name", ["mountain-car", "pendulum"])
def test_the_compiled_kernels_give_the_numpy_kernels_bits(name, monkeypatch):
    monkeypatch.delenv("ABCRL_NO_NUMBA", raising=False)
    sim = envs.make(name)
    tickets, g = 60, 40
    theta = np.repeat(wide_thetas(name, tickets), g, axis=0)
    mix = PolicyMix((RandomPolicy(3), RandomPolicy(3)), (25, 15))
    keys = np.arange(tickets, dtype=np.uint64) * np.uint64(7919) + np.uint64(11)
    low, high = sim.state_bounds(np.asarray(sim.theta_star))
    basis = RBFBasis(low, high, 4)
    runs = [
        engine.simulate_fast(
            sim, theta, mix, keys, horizon=H, gamma=0.99, features=f, ends=True, compiled=c
        )
        for f in (None, basis)
        for c in (True, False)
    ]
    for field in ("utility", "length", "terminated", "end_state"):
        for a in runs[1:]:
            assert np.array_equal(getattr(runs[0], field), getattr(a, field)), field
    assert np.array_equal(runs[2].feature_sums, runs[3].feature_sums)
    assert len(np.unique(runs[0].length)) > 20  # episodes of many lengths, both ends met
    # and through tickets, early rejection included
    job = fast_job(name, early=EarlyRejection(0.5, 20))
    compiled = compute_tickets(job, 0, 40)
    monkeypatch.setenv("ABCRL_NO_NUMBA", "1")
    through_numpy = compute_tickets(job, 0, 40)
    for field in ("theta", "utility", "distance", "complete"):
        assert np.array_equal(getattr(compiled, field), getattr(through_numpy, field)), field
    assert not compiled.complete.all()  # some tickets were stopped early


def test_sin_and_cos_are_within_an_ulp_or_two_of_libm():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-4, 4, 200_000), rng.uniform(-1e5, 1e5, 200_000)])
    x = np.concatenate([x, np.arange(-8, 9) * (np.pi / 4), [0.0, -0.0, 1e-300]])
    s, c = sin_cos(x)
    assert np.max(np.abs(s - np.sin(x))) <= 4.5e-16
    assert np.max(np.abs(c - np.cos(x))) <= 4.5e-16
    assert np.max(np.abs(cos(x) - np.cos(x))) <= 6.7e-16
    with np.errstate(invalid="ignore"):
        assert np.isnan(sin_cos(np.array([np.nan, np.inf, -np.inf]))[1]).all()
        assert np.isnan(cos(np.array([np.nan, np.inf]))).all()


def test_the_feature_sums_are_the_bases_features():
    """One accumulation of ψ is RBFBasis.features to 1e-13, the exponential to 5e-14."""
    rng = np.random.default_rng(2)
    x = -rng.exponential(8.0, 100_000)
    assert np.max(np.abs(exp_neg(x) / np.exp(x) - 1.0)[x > -50]) < 5e-14
    assert np.all(exp_neg(np.array([-50.5, -1e300, -np.inf])) == 0.0)
    basis = RBFBasis(np.array([-1.2, -0.07]), np.array([0.5, 0.07]), 4)
    states = rng.uniform([-1.5, -0.1], [0.8, 0.1], (5000, 2))
    sums = np.zeros((basis.n_features, 5000))
    live = rng.random(5000) < 0.8
    accumulate_numpy(sums, states[:, 0], states[:, 1], live, 0.3, *basis_grid(basis))
    expected = 0.3 * basis.features(states) * live[:, None]
    assert np.max(np.abs(sums.T - expected)) < 1e-13


@needs_numba
@pytest.mark.parametrize("name, stride", [("mountain-car", 3), ("mountain-car", 4),
                                          ("pendulum", 2)])  # fmt: skip
def test_a_feature_stride_takes_psi_every_mth_step_compiled_or_not(name, stride, monkeypatch):
    """Steps between strides are stepped four at a time when they can be (mountain car):
    the same bits as numpy, the same episodes as stride 1, ψ_0's sum the strides begun."""
    monkeypatch.delenv("ABCRL_NO_NUMBA", raising=False)
    sim = envs.make(name)
    theta = np.repeat(wide_thetas(name, 30), 20, axis=0)
    mix = PolicyMix((RandomPolicy(3),), (20,))
    keys = np.arange(30, dtype=np.uint64) * np.uint64(104729) + np.uint64(5)
    basis = RBFBasis(*sim.state_bounds(np.asarray(sim.theta_star)), 4)
    kw = {"horizon": H, "gamma": 0.99, "features": basis}
    runs = [engine.simulate_fast(sim, theta, mix, keys, **kw, feature_stride=m, compiled=c)
            for m, c in [(stride, True), (stride, False), (1, True)]]  # fmt: skip
    assert np.array_equal(runs[0].feature_sums, runs[1].feature_sums)
    for field in ("utility", "length", "terminated"):
        assert np.array_equal(getattr(runs[0], field), getattr(runs[2], field)), field
    begun = stride * np.ceil(runs[0].length / stride)
    np.testing.assert_allclose(runs[0].feature_sums[:, 0], 1 - 0.99**begun, rtol=1e-12)
    assert not np.allclose(runs[0].feature_sums, runs[2].feature_sums)


def test_the_uniforms_are_uniform_and_a_rows_own():
    hi, lo = row_keys(np.arange(200, dtype=np.uint64), 500)
    u, w = uniforms(hi, lo, salts(1, 1)[0])
    for v in (u, w):
        assert 0.0 < v.min() and v.max() < 1.0
        assert abs(v.mean() - 0.5) < 0.005 and abs(v.var() - 1 / 12) < 0.002
    assert abs(np.corrcoef(u, w)[0, 1]) < 0.02
    nxt, _ = uniforms(hi, lo, salts(2, 1)[0])
    assert abs(np.corrcoef(u, nxt)[0, 1]) < 0.02
    # a row's numbers are a function of its key alone
    alone = uniforms(hi[17:18], lo[17:18], salts(1, 1)[0])[0]
    assert alone[0] == u[17]
    assert len(np.unique(np.column_stack([hi, lo]), axis=0)) == hi.size


@pytest.mark.parametrize("name", ["mountain-car", "pendulum"])
def test_the_fast_physics_is_the_reference_physics(name):
    """Other random numbers, the same model: at θ* the random policy's utility and
    episode lengths agree with the reference engine's within their noise."""
    sim = envs.make(name)
    n = 4000
    ref = episodes_in_model(
        sim, sim.theta_star, n, RandomPolicy(3), stream(1, Purpose.EVAL, 0), horizon=H, gamma=0.99
    )
    fast = engine.simulate_fast(
        sim,
        np.broadcast_to(np.asarray(sim.theta_star), (n, sim.n_params)),
        PolicyMix((RandomPolicy(3),), (n,)),
        np.array([12345], dtype=np.uint64),
        horizon=H,
        gamma=0.99,
    )
    for a, b in ((ref.utility, fast.utility), (ref.length, fast.length)):
        se = np.sqrt(a.var() / n + b.var() / n)
        assert abs(a.mean() - b.mean()) < 4 * se, (a.mean(), b.mean(), se)
    assert abs(ref.terminated.mean() - fast.terminated.mean()) < 0.04


@pytest.mark.parametrize("name", ["mountain-car", "pendulum"])
def test_fast_tickets_do_not_depend_on_the_split_into_blocks(name):
    job = fast_job(name, early=EarlyRejection(2.0, 30))
    whole = compute_tickets(job, 0, 60)  # θ and keys drawn in bulk (kernels.stream_heads)
    parts = [(0, 5), (5, 23), (23, 60)]  # the first from each ticket's own generator
    assert parts[0][1] < BULK_HEADS_FROM <= parts[1][1] - parts[1][0]
    split = TicketResults.concat([compute_tickets(job, a, b) for a, b in parts])
    for field in ("ticket", "theta", "utility", "distance", "complete"):
        assert np.array_equal(getattr(whole, field), getattr(split, field)), field
    reference = compute_tickets(replace(job, engine="reference"), 0, 60)
    assert np.array_equal(whole.theta, reference.theta)  # θ_k is the prior's draw either way
    assert not np.array_equal(whole.utility, reference.utility)  # episodes are not


def test_what_the_fast_engine_cannot_run_is_refused_in_one_line():
    job = fast_job("pendulum")
    basis = RBFBasis(np.array([-1.6, -1.5]), np.array([1.6, 1.5]), 2)
    greedy = EpsilonGreedyPolicy(LinearGreedyPolicy(basis, np.zeros((3, basis.n_features))), 0.1)
    with pytest.raises(ValueError, match="uniformly random logged policies only"):
        replace(job, logged=(LoggedPolicy(greedy, 100, 7.5, 50),))
    with pytest.raises(ValueError, match="discounted episode model only"):
        replace(job, geometric=True)
    with pytest.raises(ValueError, match="engine"):
        replace(job, engine="warp")

    class MyCar(type(envs.make("mountain-car"))):
        name = "my-car"

    with pytest.raises(ValueError, match="built-in mountain-car, pendulum only, not my-car"):
        replace(fast_job("mountain-car"), simulator=MyCar())


@pytest.mark.parametrize(
    "args, says",
    [
        (["--engine", "fast", "--statistic", "utility", "--geometric"], "--geometric"),
        (["--engine", "warp"], "invalid choice: 'warp'"),
    ],
)
def test_the_cli_refuses_a_job_the_fast_engine_cannot_run(args, says, tmp_path):
    proc = subprocess.run(
        [*ABCRL, "solve", "--env", "pendulum", "--ndat", "5", *args],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=60,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert says in proc.stderr


def test_what_the_fast_engine_cannot_simulate_is_refused_before_any_work(tmp_path):
    """A gymnasium simulator, a log of a greedy policy, an online loop (it logs its own
    policies): exit 2 and one line from solve, run and online, not a traceback mid-job."""
    sim = envs.make("mountain-car")
    basis = RBFBasis(*sim.state_bounds(np.asarray(sim.theta_star)), 2)
    greedy = LinearGreedyPolicy(basis, np.arange(3 * basis.n_features, dtype=float).reshape(3, -1))
    log = join([
        observe(sim, 5, 1, horizon=50, gamma=0.99),
        observe(sim, 5, 2, horizon=50, gamma=0.99, policy=greedy),
    ])  # fmt: skip
    save_history(tmp_path / "greedy.npz", log)
    cartpole = str(Path(__file__).parent / "data" / "cartpole.toml")
    cases = [
        (["solve", cartpole, "--engine", "fast"], "not gymnasium:CartPole-v1"),
        (["run", "--no-journal", cartpole, "--engine", "fast"], "not gymnasium:CartPole-v1"),
        (["solve", "--env", "mountain-car", "--data", "greedy.npz", "--engine", "fast"],
         "uniformly random logged policies only: use --engine reference"),
        (["online", "--env", "mountain-car", "--ndat", "5", "--rounds", "2", "--episodes", "2",
          "--engine", "fast", "--no-journal"], "logs each round's deployed policy"),
    ]  # fmt: skip
    for args, says in cases:
        proc = subprocess.run(
            [*ABCRL, *args], capture_output=True, text=True, cwd=tmp_path, timeout=120
        )
        assert proc.returncode == 2, (args, proc.stderr[-1500:])
        assert "Traceback" not in proc.stderr and says in proc.stderr, (args, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_a_job_file_names_its_engine(tmp_path):
    good = tmp_path / "fast.toml"
    good.write_text(
        'simulator = "mountain-car"\nn_dat = 10\nengine = "fast"\n'
        '[statistic]\nname = "utility"\n[abc]\nn_sam = 20\nepsilon = 5.0\n'
        "[lspi]\nn_rol = 50\n[evaluation]\nepisodes = 10\n"
    )
    ran = subprocess.run(
        [*ABCRL, "solve", "--json", str(good)], capture_output=True, text=True, timeout=120
    )
    assert ran.returncode == 0, ran.stderr
    flag = subprocess.run(
        [*ABCRL, "solve", "--json", str(good), "--engine", "reference"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert flag.returncode == 0, flag.stderr
    assert ran.stdout != flag.stdout  # the flag overrides the file: another engine's answer
    bad = tmp_path / "bad.toml"
    bad.write_text('simulator = "mountain-car"\nn_dat = 10\nengine = "warp"\n')
    proc = subprocess.run([*ABCRL, "solve", str(bad)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "engine = 'warp'" in proc.stderr and "'reference' or 'fast'" in proc.stderr


@pytest.mark.parametrize("engine, policies, stride", [
    ("fast", 1, 1), ("fast", 2, 1), ("fast", 1, 5), ("reference", 1, 1), ("reference", 2, 3),
])  # fmt: skip
def test_early_rejection_with_features_stops_only_tickets_proven_far(engine, policies, stride):
    """Stopped tickets' distances are proven floors ≥ their round's ε and ≤ the distance
    they would have had; the others are the tickets simulated to the end, number for
    number: on either engine."""
    sim = envs.make("mountain-car")
    abc = AbcSettings(epsilon=3.0)  # about a tenth of the prior's draws are nearer
    settings = SolveSettings(n_dat=30, seed=4, n_trj=30, engine=engine, abc=abc,
                             feature_stride=stride)  # fmt: skip
    data = observe(sim, 30, 4, horizon=settings.horizon, gamma=settings.gamma)
    if policies == 2:  # the same episodes, logged as two (random) policies
        data = replace(data, policies=(RandomPolicy(3), RandomPolicy(3)),
                       policy=np.arange(30) % 2)  # fmt: skip
    job = ticket_job(sim, data, settings)
    assert job.early_rejection is not None and job.features is not None
    early = compute_tickets(job, 0, 300)
    full = compute_tickets(replace(job, early_rejection=None), 0, 300)
    done = early.complete
    assert 0.2 < (~done).mean() < 1.0
    assert np.array_equal(early.distance[done], full.distance[done])
    eps = job.early_rejection.threshold(early.ticket)
    assert np.all(early.distance[~done] >= eps[~done])
    assert np.all(early.distance[~done] <= full.distance[~done] * (1 + 1e-12))
    accepted = np.flatnonzero(full.distance < eps)
    assert np.all(done[accepted])  # a ticket ABC accepts is never stopped


@needs_numba
@pytest.mark.parametrize("engine, policies", [("fast", 1), ("fast", 2), ("reference", 2)])
def test_early_rejection_with_features_gives_numpys_bits_compiled(engine, policies, monkeypatch):
    """The compiled pass that sums each ticket's summaries at every check
    (abcrl.kernels.group_totals) proves the same floors as numpy's
    (abcrl.rollout.summary_totals), to the bit; the reference engine, which never
    loads numba, gives the same tickets with numba there or not."""
    monkeypatch.delenv("ABCRL_NO_NUMBA", raising=False)
    sim = envs.make("mountain-car")
    settings = SolveSettings(n_dat=30, seed=5, n_trj=30, engine=engine,
                             abc=AbcSettings(epsilon=3.0))  # fmt: skip
    data = observe(sim, 30, 5, horizon=settings.horizon, gamma=settings.gamma)
    if policies == 2:  # uneven shares: 11 and 19 of a ticket's 30 rows
        data = replace(data, policies=(RandomPolicy(3), RandomPolicy(3)),
                       policy=(np.arange(30) % 3 == 0).astype(np.int64))  # fmt: skip
    job = ticket_job(sim, data, settings)
    compiled = compute_tickets(job, 0, 200)
    monkeypatch.setenv("ABCRL_NO_NUMBA", "1")
    through_numpy = compute_tickets(job, 0, 200)
    assert 0.2 < (~compiled.complete).mean() < 1.0  # many tickets stopped, at many checks
    for field in ("theta", "utility", "distance", "complete"):
        assert np.array_equal(getattr(compiled, field), getattr(through_numpy, field)), field


def test_a_fast_job_that_never_had_a_result_says_its_samplers_may_be_compiling():
    from abcrl.services.coordinator.job import compile_hint

    job = fast_job("pendulum")
    assert "compiles its kernels" in compile_hint(job, 0)
    assert compile_hint(job, 3) == ""  # results came: a compile is not why it stopped
    assert compile_hint(replace(job, engine="reference"), 0) == ""


def test_the_kernel_cache_is_named_by_every_kernel_source(tmp_path, monkeypatch):
    """numba's cache checks only the compiled function's own file: after an edit to a
    formula inlined from another file it loaded the old machine code (the kernels then
    disagreed with numpy). The cache folder is named by a digest of all of them."""
    import shutil

    from abcrl.kernels import jit

    kernels = Path(jit.__file__).parent
    copy = tmp_path / "kernels"
    shutil.copytree(kernels, copy, ignore=shutil.ignore_patterns("__pycache__"))
    assert jit.sources_digest(copy) == jit.sources_digest()
    features = copy / "features.py"
    features.write_text(features.read_text().replace("-0.5)", "-0.25)"))
    assert jit.sources_digest(copy) != jit.sources_digest()
    assert jit.cache_dir("/given") == f"/given/kernels-{jit.sources_digest()}"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert jit.cache_dir("") == str(tmp_path / "abcrl" / f"kernels-{jit.sources_digest()}")
