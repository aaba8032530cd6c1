"""Logs from known policies: the policy kinds, the data format's version 2, the commands,
and ABC simulating each logged policy and comparing it with its own episodes."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from cluster import Cluster, same_answer, solve
from plugins.drift import PushRight

from abcrl import envs
from abcrl.allow import Allow, NotAllowed
from abcrl.basis import RBFBasis
from abcrl.files.datafile import DataFileError, load_history, save_history
from abcrl.history import join
from abcrl.net.jobspec import job_from_wire, job_to_wire
from abcrl.net.messages import decode, encode
from abcrl.policies import (
    EpsilonGreedyPolicy,
    LinearGreedyPolicy,
    RandomPolicy,
    policy_from_dict,
)
from abcrl.policy_mix import PolicyMix
from abcrl.sequential import SolveSettings, observe, ticket_job
from abcrl.statistics import FeatureSummary
from abcrl.tickets import EarlyRejection, TicketResults, compute_tickets, split_episodes

ABCRL = [sys.executable, "-m", "abcrl"]
H, GAMMA = SolveSettings().horizon, SolveSettings().gamma


def greedy(sim) -> LinearGreedyPolicy:
    low, high = sim.state_bounds(sim.theta_star_array())
    basis = RBFBasis(low, high, 2)
    w = np.random.default_rng(0).normal(size=(sim.n_actions, basis.n_features))
    return LinearGreedyPolicy(basis, w)


def test_epsilon_greedy_is_its_base_at_0_uniform_at_1_and_reproducible_per_row():
    sim = envs.make("mountain-car")
    base = greedy(sim)
    states = np.random.default_rng(1).uniform(-1, 0.5, (4000, 2)) * [1, 0.1]
    u = np.random.default_rng(2).random((4000, 2))
    assert np.array_equal(EpsilonGreedyPolicy(base, 0.0).act(states, u), base.act(states))
    mixed = EpsilonGreedyPolicy(base, 1.0).act(states, u)
    assert abs(np.bincount(mixed, minlength=3) / 4000 - 1 / 3).max() < 0.03
    half = EpsilonGreedyPolicy(base, 0.5)
    assert np.array_equal(half.act(states[:10], u[:10]), half.act(states, u)[:10])
    with pytest.raises(ValueError, match=r"epsilon must be a finite number in \[0, 1\]"):
        EpsilonGreedyPolicy(base, 1.5)


def test_every_kind_round_trips_through_plain_data():
    sim = envs.make("mountain-car")
    for pol in (RandomPolicy(3), greedy(sim), EpsilonGreedyPolicy(greedy(sim), 0.1)):
        again = policy_from_dict(json.loads(json.dumps(pol.to_dict())))
        assert again.to_dict() == pol.to_dict()
    with pytest.raises(ValueError, match="unknown policy kind 'lookup'"):
        policy_from_dict({"kind": "lookup"})
    with pytest.raises(ValueError, match="policy kind 'random' has no field 'extra'"):
        policy_from_dict({"kind": "random", "n_actions": 3, "extra": 1})


def test_a_users_policy_class_loads_only_where_its_module_is_allowed():
    d = {"kind": "plugins.drift:PushRight", "params": {"p": 0.7}}
    sys.modules.pop("plugins.drift", None)
    with pytest.raises(NotAllowed, match=r"start the worker with --allow plugins\.drift"):
        policy_from_dict(d, Allow())
    assert "plugins.drift" not in sys.modules  # refused before the import
    pol = policy_from_dict(d, Allow(("plugins",)))
    assert pol.to_dict() == d


@pytest.mark.parametrize("suffix", [".npz", ".jsonl"])
def test_a_history_keeps_its_policies_and_which_episode_is_whose(tmp_path, suffix):
    sim = envs.make("mountain-car")
    pol = EpsilonGreedyPolicy(greedy(sim), 0.2)
    data = observe(sim, 6, 3, horizon=H, gamma=GAMMA, policy=pol)
    path = tmp_path / f"log{suffix}"
    save_history(path, data)
    back = load_history(path, sim, gamma=GAMMA)
    assert [p.to_dict() for p in back.policies] == [pol.to_dict()]
    assert back.policy.tolist() == [0] * 6
    assert np.array_equal(back.utility, data.utility)


def test_a_log_whose_actions_its_greedy_policy_never_takes_is_refused_where_it_first_does(
    tmp_path,
):
    """Labelled with the wrong policy, a log would be simulated under it without a word."""
    sim = envs.make("mountain-car")
    pol = greedy(sim)
    data = join([
        observe(sim, 2, 3, horizon=H, gamma=GAMMA),
        observe(sim, 3, 4, horizon=H, gamma=GAMMA, policy=pol),
        observe(sim, 2, 5, horizon=H, gamma=GAMMA, policy=EpsilonGreedyPolicy(pol, 0.0)),
    ])  # fmt: skip
    path = tmp_path / "log.jsonl"
    save_history(path, data)
    assert load_history(path, sim, gamma=GAMMA).policy.tolist() == [0, 0, 1, 1, 1, 2, 2]
    lines = path.read_text().splitlines()
    for line_no, policy in ((4, "1 (linear-greedy"), (7, "2 (epsilon-greedy")):
        episode = json.loads(lines[line_no - 1])
        taken = episode["actions"][1]
        episode["actions"][1] = (taken + 1) % 3
        tampered = lines.copy()
        tampered[line_no - 1] = json.dumps(episode)
        path.write_text("\n".join(tampered) + "\n")
        with pytest.raises(DataFileError) as err:
            load_history(path, sim, gamma=GAMMA)
        assert str(err.value).startswith(
            f"{path}:{line_no}: step 1 took action {(taken + 1) % 3}, which its policy "
            f"{policy}, deterministic) never takes there (it takes {taken}); 1 of its "
        ), str(err.value)


def test_a_version_1_file_is_of_the_random_policy(tmp_path):
    path = tmp_path / "old.jsonl"
    path.write_text(
        json.dumps(
            {
                "states": [[-0.5, 0.0], [-0.5, 0.0]],
                "actions": [1],
                "rewards": [-1],
                "terminal": False,
            }
        )
        + "\n"
    )
    back = load_history(path, envs.make("mountain-car"), gamma=GAMMA)
    assert [p.to_dict() for p in back.policies] == [{"kind": "random", "n_actions": 3}]


def test_a_bad_policy_in_a_history_is_one_line(tmp_path):
    sim = envs.make("mountain-car")
    data = observe(sim, 2, 3, horizon=H, gamma=GAMMA)
    path = tmp_path / "log.jsonl"
    save_history(path, data)
    lines = path.read_text().splitlines()
    path.write_text("\n".join([lines[0], lines[1].replace('"policy": 0', '"policy": 4'), lines[2]]))
    listed = r"policy 4 is not one of its policies: the file lists 1, numbered 0 … 0"
    with pytest.raises(DataFileError, match=listed):
        load_history(path, sim, gamma=GAMMA)
    path.write_text("\n".join([lines[0].replace('"n_actions": 3', '"n_actions": 5'), *lines[1:]]))
    with pytest.raises(DataFileError, match="policy 0 has 5 actions; mountain-car has 3"):
        load_history(path, sim, gamma=GAMMA)
    path.write_text("\n".join(['{"abcrl_history": 2}', *lines[1:]]))  # was read as random
    with pytest.raises(DataFileError, match=r"log\.jsonl:1: a version 2 header needs its policies"):
        load_history(path, sim, gamma=GAMMA)


def test_n_trj_is_shared_in_the_logged_proportions_with_one_episode_each_at_least():
    assert split_episodes(100, (10, 90)) == (10, 90)
    assert split_episodes(100, (1, 1, 1)) == (34, 33, 33)
    assert split_episodes(10, (1, 999)) == (1, 9)
    assert sum(split_episodes(100, (10,) * 11)) == 100
    with pytest.raises(ValueError, match="N_trj = 2 cannot give each of the 3 logged policies"):
        split_episodes(2, (5, 5, 5))


def mixed_log(sim, n_random=30, n_greedy=30, seed=3):
    """Episodes of the random policy and of a greedy one, joined as one log."""
    a = observe(sim, n_random, seed, horizon=H, gamma=GAMMA)
    b = observe(sim, n_greedy, seed + 1, horizon=H, gamma=GAMMA, policy=greedy(sim))
    return join([a, b])


def test_each_logged_policy_is_simulated_and_compared_with_its_own_episodes():
    sim = envs.make("mountain-car")
    data = mixed_log(sim)
    settings = SolveSettings(n_dat=60, n_trj=20, statistic="utility")
    job = ticket_job(sim, data, settings)
    assert [(lp.n_dat, lp.n_trj) for lp in job.logged] == [(30, 10), (30, 10)]
    assert [type(lp.policy).__name__ for lp in job.logged] == ["RandomPolicy", "LinearGreedyPolicy"]
    a, b = job.logged
    # The same pooled data with the policies' means swapped: a statistic that pooled the
    # log would not see the difference; compared policy by policy, θ near θ* fits the
    # true assignment far better.
    swapped = replace(
        job,
        logged=(replace(a, data_utility=b.data_utility), replace(b, data_utility=a.data_utility)),
    )
    assert swapped.data_utility == job.data_utility
    right, wrong = (compute_tickets(j, 0, 40).distance for j in (job, swapped))
    assert np.median(right) < 0.7 * np.median(wrong)
    assert abs(a.data_utility - b.data_utility) > 10  # the policies do differ


def test_a_mixed_log_gives_the_same_tickets_in_any_split_and_with_early_rejection():
    sim = envs.make("mountain-car")
    settings = SolveSettings(n_dat=60, n_trj=20, statistic="utility")
    job = replace(ticket_job(sim, mixed_log(sim), settings), early_rejection=None)
    whole = compute_tickets(job, 0, 30)
    assert whole.complete.all()
    parts = TicketResults.concat([compute_tickets(job, 0, 7), compute_tickets(job, 7, 30)])
    for f in ("theta", "utility", "distance"):
        assert np.array_equal(getattr(whole, f), getattr(parts, f))
    early = replace(job, early_rejection=EarlyRejection(5.0, 10))
    cut = compute_tickets(early, 0, 30)
    assert 0 < np.count_nonzero(~cut.complete) < 30
    done = cut.complete
    assert np.array_equal(cut.distance[done], whole.distance[done])
    assert np.all(cut.distance[~done] >= 5.0 * 2.0 ** (np.arange(30)[~done] // 10))
    assert np.all(cut.distance[~done] <= whole.distance[~done] + 1e-9)


def test_the_ends_statistic_sees_where_and_whether_episodes_ended():
    sim = envs.make("mountain-car")
    data = mixed_log(sim, 10, 10)
    job = ticket_job(sim, data, SolveSettings(n_dat=20, n_trj=10, statistic="ends"))
    f = job.features
    assert f.ends and f.n_policies == 2 and f.per_policy == 1 + f.basis.n_features + 1 + 2
    per = f.data.reshape(2, -1)
    ended = [data.terminated[data.policy == i].mean() for i in range(2)]
    assert per[:, 1 + f.basis.n_features].tolist() == ended
    res = compute_tickets(job, 0, 5)
    assert np.all(np.isfinite(res.distance)) and np.all(res.distance >= 0)
    wire = job_from_wire(decode(encode("job_spec", job_to_wire("j", job)), "job_spec")[1])
    assert np.array_equal(compute_tickets(wire, 0, 5).distance, res.distance)


def test_several_policies_are_compared_one_by_one_and_as_the_whole_log():
    basis = RBFBasis([0.0], [1.0], 1)  # per policy [utility, ψ_0, ψ_1]
    half = np.sqrt(0.5)
    f = FeatureSummary(basis, np.zeros(6), np.full(6, half), False, [0.5, 0.5], np.ones(3))
    opposite = [1.0, 0, 0, -1.0, 0, 0]  # each policy off by 1, the whole log not at all
    together = [1.0, 0, 0, 1.0, 0, 0]  # each policy off by 1 the same way
    # d² = (P·whole² + Σ share·policy²) / (P + 1), P = 2
    np.testing.assert_allclose(f.distance(np.array([opposite, together])),
                               [np.sqrt(1 / 3), 1.0])  # fmt: skip
    with pytest.raises(ValueError, match="shares must be positive and sum to 1"):
        FeatureSummary(basis, np.zeros(6), np.ones(6), False, [0.5, 0.6], np.ones(3))
    with pytest.raises(ValueError, match="both shares and log weights"):
        FeatureSummary(basis, np.zeros(6), np.ones(6), False, [0.5, 0.5])
    sim = envs.make("mountain-car")
    job = ticket_job(
        sim, mixed_log(sim, 10, 30), SolveSettings(n_dat=40, n_trj=20, statistic="features")
    )
    np.testing.assert_allclose(job.features.shares, [0.25, 0.75])
    assert job.features.log_weights.size == job.features.per_policy
    data = observe(sim, 10, 3, horizon=H, gamma=GAMMA)
    one = ticket_job(sim, data, SolveSettings(n_dat=10, statistic="features"))
    assert one.features.shares is None  # one policy: the log is the policy


def test_data_generate_logs_a_solved_policy_and_check_counts_episodes_per_policy(tmp_path):
    def abcrl(*args):
        return subprocess.run([*ABCRL, *args], capture_output=True, text=True, cwd=tmp_path)

    job = ["--env", "mountain-car", "--ndat", "5", "--nsam", "50", "--nrol", "200"]
    assert abcrl("solve", *job, "--eval-episodes", "5", "--out", "out").returncode == 0
    policy = ["--policy", "out/policy.npz", "--policy-epsilon", "0.1"]
    made = abcrl(
        "data", "generate", "--env", "mountain-car", "--ndat", "7", *policy, "--out", "log.npz"
    )
    assert made.returncode == 0, made.stderr
    check = abcrl("data", "check", "log.npz", "--env", "mountain-car", "--json")
    assert json.loads(check.stdout)["policies"] == [{"policy": "epsilon-greedy", "episodes": 7}]
    solved = abcrl("solve", "--env", "mountain-car", "--data", "log.npz", "--nsam", "50",
                   "--nrol", "200", "--eval-episodes", "5", "--json")  # fmt: skip
    assert solved.returncode == 0, solved.stderr
    logged = json.loads(solved.stdout)["logged"]
    assert [(r["policy"]["kind"], r["episodes"], r["simulated"]) for r in logged] == [
        ("epsilon-greedy", 7, 100)
    ]
    save_history(tmp_path / "mixed.npz", mixed_log(envs.make("mountain-car"), 3, 3))
    few = abcrl("solve", "--env", "mountain-car", "--data", "mixed.npz", "--ntrj", "1")
    assert few.returncode == 2 and len(few.stderr.strip().splitlines()) == 1, few.stderr
    assert "N_trj = 1 cannot give each of the 2 logged policies" in few.stderr


def test_a_cluster_simulates_a_users_logged_policy_only_where_it_is_allowed(tmp_path, monkeypatch):
    """A log of the random policy and of a user's class: the samplers that allow the class
    give solve's answer; one that does not refuses the job, naming the module."""
    monkeypatch.setenv("PYTHONPATH", str(Path(__file__).resolve().parent))  # plugins.drift
    sim = envs.make("mountain-car")
    push = observe(sim, 12, 5, horizon=H, gamma=GAMMA, policy=PushRight(0.7))
    save_history(tmp_path / "mixed.npz", join([observe(sim, 8, 4, horizon=H, gamma=GAMMA), push]))
    job = ["--env", "mountain-car", "--data", str(tmp_path / "mixed.npz"), "--statistic",
           "utility", "--nsam", "200", "--nrol", "300", "--eval-episodes", "50"]  # fmt: skip
    solved = solve(job)
    assert [r["policy"]["kind"] for r in solved["logged"]] == ["random", "plugins.drift:PushRight"]
    c = Cluster(tmp_path)
    try:
        c.sampler("s-strict")
        c.sampler("s-open", "--allow", "plugins")
        c.planner("p-1")
        out = c.run([*job, "--no-journal", "--timeout", "30"]).json(timeout=240)
    finally:
        c.stop()
    same_answer(solved, out)
    assert list(out["refused"]) == ["s-strict"]
    assert (
        "policy 'plugins.drift:PushRight' (module plugins.drift) is not allowed here"
        in (out["refused"]["s-strict"])
    )


def test_a_mix_acts_bit_for_bit_as_its_policies_one_by_one():
    """Stacked linear-greedy evaluation (per-row basis and weights) is only faster."""
    sim = envs.make("mountain-car")
    rng = np.random.default_rng(5)

    def other_greedy(seed, k=4):
        low, high = sim.state_bounds(sim.default_prior().sample(np.random.default_rng(seed), 1))
        basis = RBFBasis(low[0], high[0], k)
        return LinearGreedyPolicy(basis, rng.normal(size=(3, basis.n_features)))

    policies = (RandomPolicy(3), other_greedy(1), EpsilonGreedyPolicy(other_greedy(2), 0.3),
                PushRight(0.6), other_greedy(3), other_greedy(4, k=3))  # fmt: skip
    for pols, counts in ((policies[:5], (3, 4, 5, 2, 6)), (policies, (3, 4, 5, 2, 6, 1))):
        mix = PolicyMix(pols, counts)
        g = sum(counts)
        rows = np.arange(40 * g)
        rows = rows[rng.random(rows.size) < 0.7]  # as after compaction
        states = rng.uniform([-1.5, -0.08], [0.6, 0.08], (rows.size, 2))
        u = rng.random((rows.size, mix.n_uniforms))
        which = mix.segment_of_rows(rows)
        alone = np.zeros(rows.size, dtype=np.int64)
        for i, pol in enumerate(pols):
            m = which == i
            alone[m] = pol.act(states[m], u[m, : pol.n_uniforms])
        assert np.array_equal(mix.act(states, u, rows), alone)
        moved = states[::-1].copy()  # the same rows a step later: the tables are reused
        again = np.zeros(rows.size, dtype=np.int64)
        for i, pol in enumerate(pols):
            m = which == i
            again[m] = pol.act(moved[m], u[m, : pol.n_uniforms])
        assert np.array_equal(mix.act(moved, u, rows), again)
    # one basis shape: the linear ones act together; two shapes: each alone
    assert PolicyMix(policies[:5], (1,) * 5)._plan.stacked.tolist() == [1, 2, 4]
    assert PolicyMix(policies, (1,) * 6)._plan.stacked.size == 0


def test_data_generate_refuses_a_policy_file_it_cannot_use_in_one_line(tmp_path):
    three_d = {"kind": "linear-greedy", "basis": {"kind": "rbf", "low": [0, 0, 0],
               "high": [1, 1, 1], "k": 4}, "weights": [[0.0] * 65] * 3}  # fmt: skip
    (tmp_path / "lg3d.json").write_text(json.dumps(three_d))
    (tmp_path / "junk.npz").write_text("not an archive")
    np.savez(tmp_path / "partial.npz", low=np.zeros(2))
    for name, text in (
        ("lg3d.json", "has a basis over 3 state variables; mountain-car has 2"),
        ("junk.npz", "not an npz file"),
        ("partial.npz", "no array 'high'"),
    ):
        proc = subprocess.run(
            [*ABCRL, "data", "generate", "--env", "mountain-car", "--ndat", "2", "--policy",
             str(tmp_path / name), "--out", str(tmp_path / "o.npz")],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert proc.returncode == 2, proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1 and text in proc.stderr, proc.stderr


def test_a_planned_policy_refuses_states_of_another_width_naming_the_shape():
    """A grid policy acted on 3-wide states of a 2-D grid; a basis failed inside numpy."""
    from abcrl.basis import RBFBasis
    from abcrl.grid import Grid
    from abcrl.policies import GridGreedyPolicy, LinearGreedyPolicy

    basis = RBFBasis(np.zeros(2), np.ones(2), 2)
    linear = LinearGreedyPolicy(basis, np.zeros((3, basis.n_features)))
    grid = Grid(np.zeros(2), np.ones(2), cells=3)
    gridded = GridGreedyPolicy(grid, np.zeros((3, grid.n_points)))
    for policy in (linear, gridded):
        assert policy.act(np.zeros((4, 2))).tolist() == [0, 0, 0, 0]
        for states in (np.zeros((4, 3)), np.zeros((4, 1)), np.zeros(4)):
            with pytest.raises(ValueError, match=r"states must be \(n, 2\), got \(4"):
                policy.act(states)
