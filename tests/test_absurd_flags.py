"""Absurd sizes, seeds, timeouts and thresholds are refused before any work, exit 2.

Unchecked, ``--eval-episodes 10⁸`` allocated 24 GB, ``--seed 10²³`` killed ``run``
in msgpack and ``--plan-timeout 1e300`` ended in a traceback. Each command here
runs under a 4 GB address-space limit and a timeout, so that a regression fails
the test (a MemoryError traceback, a timeout) instead of eating the machine.
"""

from __future__ import annotations

import os
import resource
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from abcrl.limits import MAX_SEED, max_local_workers
from abcrl.rejection import AbcSettings
from abcrl.sequential import SolveSettings
from abcrl.tickets import round_epsilon

ABCRL = [sys.executable, "-m", "abcrl"]
BIG = "100000000"  # 10⁸
SEED = "99999999999999999999999"
ENV = ["--env", "pendulum"]


def _small_address_space() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))


def refused(args: list[str], cwd: Path) -> str:
    """The one line that refuses ``abcrl ARGS`` (argparse's usage summary aside).

    In a session of its own, killed whole on a timeout: a regression that starts
    work (a pool of 10⁵ workers, say) leaves nothing behind.
    """
    p = subprocess.Popen(
        [*ABCRL, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=cwd,
        preexec_fn=_small_address_space,
        start_new_session=True,
        env=dict(os.environ, ABCRL_JOURNAL=str(cwd / "journal.sqlite")),
    )
    try:
        _, stderr = p.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.communicate()
        raise AssertionError(f"abcrl {' '.join(args)} started work instead of refusing") from None
    proc = subprocess.CompletedProcess(p.args, p.returncode, "", stderr)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
    lines = [x for x in proc.stderr.splitlines() if "error:" in x or x.startswith("abcrl ")]
    assert len(lines) == 1, proc.stderr
    return lines[0]


#: 101² points × 3 actions × 20 samples × 10 models: 6.1 million simulated transitions.
POOLED_TOO_MANY = ["--grid-samples", "20", "--plan-models", "10", "--accept", "10"]

SOLVE_AND_RUN = [
    (["--ndat", "10", "--eval-episodes", BIG], "eval_episodes × eval_horizon"),
    (["--ndat", BIG], "N_dat × H"),
    (["--ndat", "10", "--lspi-select", BIG], "select_episodes × H"),
    (["--ndat", "10", "--seed", SEED], SEED),
    (["--ndat", "10", "--seed", str(MAX_SEED + 1)], str(MAX_SEED + 1)),
    (["--ndat", "10", "--epsilon", "1", "--max-rounds", "1100", "--nsam", "1"], "2^(max_rounds"),
    (["--ndat", "10", "--nearest", "--statistic", "hoeffding"], "nearest rule with the hoeffding"),
    (["--ndat", "10", "--nearest", "--accept", "50", "--nsam", "20"], "accept = 50"),
    (["--ndat", "10", "--planner", "value-iteration", "--grid-cells", "5000"], "grid points"),
    (["--ndat", "10", "--plan-models", "5", "--accept", "4"], "larger than the posterior sample"),
    (["--ndat", "10", "--grid-samples", "4"], "with --planner lspi they would do nothing"),
    (["--ndat", "10", "--sampler", "smc", "--smc-population", "0"], "integer in 2 … 20000"),
    (["--ndat", "10", "--sampler", "smc", "--nsam", "500"], "(n_sam 500) are the rejection"),
    (["--ndat", "10", "--planner", "lspi", "--fqi-trees", "4"], "with --planner lspi they"),
    (["--ndat", "10", "--planner", "fqi", "--fqi-trees", "100"], "nodes: at most 524288"),
    (["--ndat", "10", "--planner", "fqi", "--fqi-min-leaf", str(2**63)], "fqi min_leaf"),
    (["--ndat", "10", "--planner", "value-iteration", *POOLED_TOO_MANY], "× models"),
]


@pytest.mark.parametrize("command", ["solve", "run"])
@pytest.mark.parametrize(("args", "named"), SOLVE_AND_RUN, ids=[a[-1] for a, _ in SOLVE_AND_RUN])
def test_solve_and_run_refuse_absurd_values(command, args, named, tmp_path):
    assert named in refused([command, *ENV, *args], tmp_path)


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--samplers", "100000"], "100000"),
        (["--planners", "100000"], "100000"),
        (["--plan-timeout", "1e300"], "1e+300"),
        (["--timeout", "1e300"], "1e+300"),
        (["--timeout", "86401"], "86401"),
    ],
)
def test_run_refuses_absurd_workers_and_timeouts(args, named, tmp_path):
    line = refused(["run", *ENV, "--ndat", "10", *args], tmp_path)
    assert named in line
    assert ("per core" in line) or ("a day" in line), line


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["data", "generate", *ENV, "--ndat", BIG, "--out", "x.npz"], "N_dat × H"),
        (["data", "generate", *ENV, "--ndat", "10", "--seed", SEED, "--out", "x.npz"], SEED),
        (["experiment", "offline", "--env", "pendulum", "--samplers", "100000"], "per core"),
        (["experiment", "offline", "--env", "pendulum", "--planners", "100000"], "per core"),
        (["experiment", "offline", "--env", "pendulum", "--workers", "100000"], "per core"),
        (["experiment", "offline", "--env", "pendulum", "--eval-episodes", BIG], "eval_episodes"),
        (["experiment", "offline", "--env", "pendulum", "--ndat", f"1,{BIG}"], "N_dat × H"),
        (["experiment", "offline", "--env", "pendulum", "--runs", "1000000000"], "runs"),
        (["experiment", "offline", "--env", "pendulum", "--seed", SEED], SEED),
        (["experiment", "offline", *ENV, "--planner", "value-iteration", "--grid-cells", "5000"],
         "grid points × actions"),
        (["experiment", "value-distribution", "--true-episodes", BIG], "true_episodes × H"),
        (["experiment", "value-distribution", "--ndat", BIG], "N_dat × H"),
    ],
)
def test_the_other_commands_refuse_the_same_quantities(args, named, tmp_path):
    if args[0] == "experiment":
        args = [*args, "--out", str(tmp_path / "out")]
    assert named in refused(args, tmp_path)
    assert not (tmp_path / "out").exists() and not (tmp_path / "x.npz").exists()


@pytest.mark.parametrize(
    ("table", "named"),
    [
        ("[evaluation]\nepisodes = 100000000\n", "eval_episodes × eval_horizon"),
        ("[abc]\nepsilon = 1.0\nmax_rounds = 1100\nn_sam = 1\n", "2^(max_rounds"),
        # 3 × 4097 weights; 918,000 transitions × 1025 features (a 3.8 GB float32 copy)
        ("[lspi]\nrbf_per_dim = 64\n", "LSPI's weights, actions × (1 + K^D) = 3 × 4097"),
        ("[lspi]\nrbf_per_dim = 32\n", "LSPI's cells, N_rol × H × (1 + K^D) = 918,000 × 1025"),
    ],
)
def test_a_job_file_with_absurd_values_is_refused(table, named, tmp_path):
    (tmp_path / "job.toml").write_text(f'simulator = "pendulum"\nn_dat = 10\n{table}')
    for command in ("solve", "run"):
        line = refused([command, "job.toml"], tmp_path)
        assert "job.toml" in line and named in line, line


@pytest.mark.parametrize(
    ("make", "named"),
    [
        (lambda: SolveSettings(eval_episodes=10**8), "eval_episodes × eval_horizon"),
        (lambda: SolveSettings(n_dat=10**8), "N_dat × H"),
        (lambda: SolveSettings(seed=2**64), "seed"),
        (lambda: AbcSettings(epsilon=1.0, max_rounds=1100, n_sam=1), "2^(max_rounds"),
    ],
)
def test_the_library_refuses_them_too(make, named):
    with pytest.raises(ValueError, match=named.replace("^", r"\^").replace("(", r"\(")):
        make()


def test_a_local_cluster_or_a_cluster_job_refuses_them_before_starting_anything():
    from abcrl.services.coordinator.api import solve_on_cluster
    from abcrl.services.coordinator.cluster import LocalCluster

    with pytest.raises(ValueError, match="per core"):
        LocalCluster(max_local_workers() + 1, 1)
    with pytest.raises(ValueError, match="a day"):
        solve_on_cluster(None, None, SolveSettings(), None, plan_timeout=1e300)


def test_a_tiny_epsilon_doubles_far_without_overflow():
    # ε₀ = 5e-324 (the smallest double) doubled 1099 times is 2^25: finite, allowed.
    abc = AbcSettings(epsilon=5e-324, max_rounds=1100, n_sam=1)
    assert round_epsilon(abc.epsilon, abc.max_rounds - 1) == 2.0**25
    assert list(round_epsilon(0.01, [0, 3])) == [0.01, 0.08]  # exact doublings, as before
