import json
import subprocess
import sys

import pytest

SMALL = ["--nsam", "200", "--nrol", "200", "--eval-episodes", "50"]


def abcrl(*args, check=True):
    proc = subprocess.run(
        [sys.executable, "-m", "abcrl", *args], capture_output=True, text=True, timeout=300
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"exit {proc.returncode}: {proc.stderr}")
    return proc


def without_timings(result):
    return {k: v for k, v in result.items() if k != "seconds"}


@pytest.mark.parametrize("env", ["pendulum", "mountain-car"])
def test_solve_json_is_complete_and_repeatable(env):
    args = [
        "solve",
        "--env",
        env,
        "--ndat",
        "5",
        "--seed",
        "4",
        "--statistic",
        "utility",
        "--json",
        *SMALL,
    ]
    first = json.loads(abcrl(*args).stdout)
    second = json.loads(abcrl(*args).stdout)
    assert without_timings(first) == without_timings(second)
    for key in (
        "env",
        "seed",
        "n_dat",
        "accepted",
        "statistic",
        "epsilon",
        "rounds",
        "tickets_simulated",
        "policy",
        "values",
        "seconds",
    ):
        assert key in first, key
    assert first["env"] == env and first["seed"] == 4 and first["n_dat"] == 5
    assert set(first["accepted"]) >= {"ticket", "theta", "distance"}
    assert set(first["policy"]) >= {"weights", "basis"}
    assert set(first["values"]) == {"abc_lspi", "lspi", "random"}
    assert set(first["seconds"]) >= {"abc", "planning", "lspi", "total"}
    assert len(first["policy"]["weights"]) == 3 and len(first["policy"]["weights"][0]) == 17
    assert first["statistic"] == "utility"
    assert first["accepted"]["distance"] < first["epsilon"]
    other = json.loads(abcrl(*args[:5], "--seed", "5", *args[7:]).stdout)
    assert other["accepted"]["theta"] != first["accepted"]["theta"]


def test_solve_prints_a_readable_summary():
    out = abcrl("solve", "--env", "pendulum", "--ndat", "3", *SMALL).stdout
    assert "accepted ticket" in out and "ABC-LSPI" in out and "random policy" in out


@pytest.mark.parametrize(
    "args,message",
    [
        (
            ["--env", "cartpole", "--ndat", "5"],
            "unknown simulator 'cartpole'; registered: mountain-car",
        ),
        (["--env", "pendulum", "--ndat", "0"], "--ndat: must be an integer ≥ 1, got '0'"),
        (["--env", "pendulum", "--ndat", "ten"], "--ndat: must be an integer ≥ 1, got 'ten'"),
        (
            ["--env", "pendulum", "--ndat", "5", "--epsilon", "0"],
            "--epsilon: must be a finite number > 0, got '0'",
        ),
        (
            ["--env", "pendulum", "--ndat", "5", "--epsilon", "nan"],
            "--epsilon: must be a finite number > 0, got 'nan'",
        ),
        (
            ["--env", "pendulum", "--ndat", "5", "--delta", "1"],
            "--delta: must be a finite number in (0, 1), got '1'",
        ),
        (
            ["--env", "pendulum", "--ndat", "5", "--seed", "-3"],
            "--seed: must be an integer ≥ 0, got '-3'",
        ),
        (["--env", "pendulum", "--ndat", "5", "--statistic", "ks"], "invalid choice: 'ks'"),
        (["--ndat", "5"], "required: --env (or a job file)"),
        (["--env", "pendulum"], "give exactly one of --ndat N (draw the data) and --data FILE"),
    ],
)
def test_bad_arguments_exit_2_with_a_message(args, message):
    proc = abcrl("solve", *args, check=False)
    assert proc.returncode == 2
    assert message in proc.stderr
    assert proc.stdout == ""


def test_an_unknown_flag_is_said_by_its_command_and_version_is_printed():
    proc = abcrl("solve", "--env", "pendulum", "--ndat", "5", "--deploy", check=False)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.strip() == (
        "abcrl solve: unrecognized arguments: --deploy (see abcrl solve --help)"
    )  # it used to be said by "abcrl", pointing at abcrl --help
    proc = abcrl("data", "join", "a.npz", "--bogus", check=False)
    assert proc.returncode == 2 and proc.stderr.startswith("abcrl data join: ")
    version = abcrl("--version")
    assert version.returncode == 0 and version.stdout.strip().startswith("abcrl ")


def test_no_acceptance_exits_1_with_the_reason():
    proc = abcrl(
        "solve",
        "--env",
        "pendulum",
        "--ndat",
        "5",
        "--statistic",
        "utility",
        "--epsilon",
        "1e-12",
        "--max-rounds",
        "1",
        "--nsam",
        "5",
        check=False,
    )
    assert proc.returncode == 1
    assert "no model accepted in 1 rounds of 5 draws" in proc.stderr


def test_envs_lists_parameters():
    out = abcrl("envs").stdout
    assert "x_min    θ*=-1.2     prior U(-1.8, -0.6)" in out
    assert "pendulum" in out


# -- bad input found by a new user's trial: one line, the right exit code, no traceback


def _one_line(proc) -> str:
    lines = [x for x in proc.stderr.splitlines() if x.strip()]
    assert "Traceback" not in proc.stderr, proc.stderr
    assert len(lines) == 1, proc.stderr
    return lines[0]


@pytest.mark.parametrize(
    "args,says",
    [
        (["run", "--env", "pendulum", "--ndat", "5", "--connect", "bogus"], "'bogus' is not"),
        (["sampler", "--connect", "bogus"], "endpoint 'bogus' is not PROTOCOL/ADDRESS:PORT"),
        (["router", "--listen", "bogus"], "endpoint 'bogus' is not PROTOCOL/ADDRESS:PORT"),
        (["run", "--env", "pendulum", "--ndat", "5", "--config", "BAD"], "line:column 1:1"),
        (["sampler", "--connect", "tcp/127.0.0.1:1", "--config", "/nonexistent"], "not exist"),
        (
            [
                "run",
                "--env",
                "pendulum",
                "--ndat",
                "5",
                "--samplers",
                "1",
                "--connect",
                "tcp/127.0.0.1:1",
            ],
            "not with --connect",
        ),
        (["solve", "--env", "pendulum", "--ndat", "0"], "--ndat: must be an integer ≥ 1"),
        (["run", "--resume", "job-1", "--journal", "MISSING"], "no journal at"),
        (["run", "--resume", ""], "--resume: must be a job or loop id"),  # not "--env required"
        (["online", "--resume", " "], "--resume: must be a job or loop id"),
    ],
)
def test_bad_endpoints_configs_and_flags_are_one_line_and_exit_2(args, says, tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ bad json5")
    args = [str(bad) if a == "BAD" else str(tmp_path / "j.sqlite") if a == "MISSING" else a
            for a in args]  # fmt: skip
    proc = abcrl(*args, check=False)
    assert proc.returncode == 2, proc.stderr
    assert says in _one_line(proc)
    assert not (tmp_path / "j.sqlite").exists()  # --resume made no empty journal


def test_unwritable_outputs_are_one_line_and_exit_1(tmp_path):
    proc = abcrl("data", "generate", "--env", "pendulum", "--ndat", "2",
                 "--out", str(tmp_path / "no" / "x.npz"), check=False)  # fmt: skip
    assert proc.returncode == 1
    assert "cannot write" in _one_line(proc)
    proc = abcrl("experiment", "offline", "--env", "pendulum", "--ndat", "2", "--runs", "1",
                 "--out", "/proc/abcrl-exp", "--no-plot", check=False)  # fmt: skip
    assert proc.returncode == 1
    assert "cannot write /proc/abcrl-exp" in proc.stderr and "Traceback" not in proc.stderr


def test_an_experiment_folder_refuses_runs_with_other_options(tmp_path):
    out = str(tmp_path / "exp")
    small = ["experiment", "offline", "--env", "pendulum", "--ndat", "2", "--runs", "1",
             "--out", out, "--no-plot", "--nrol", "20", "--eval-episodes", "5"]  # fmt: skip
    assert abcrl(*small, "--nsam", "20").returncode == 0
    again = abcrl(*small, "--nsam", "30", check=False)
    assert again.returncode == 2
    assert "holds runs with seed 0 and options" in again.stderr
    assert abcrl(*small, "--nsam", "20", "--runs", "2").returncode == 0  # more runs: fine


def test_ctrl_c_in_a_command_is_one_line_and_exit_130(monkeypatch, capsys):
    """solve and data generate gave KeyboardInterrupt's traceback (run, online and
    experiment said one line)."""
    import abcrl.cli.data as data_cli
    from abcrl.cli import main

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(data_cli, "generate", interrupted)
    assert main(["data", "generate", "--env", "pendulum", "--ndat", "5", "--out", "x.npz"]) == 130
    assert capsys.readouterr().err.splitlines() == ["abcrl data generate: interrupted"]
