"""Bad files and names: one clear line and exit 2. Results: written whole or not at all."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest

from abcrl import envs
from abcrl.experiments.offline import COLUMNS, RunsFile
from abcrl.files import atomic
from abcrl.files.datafile import DataFileError, load_history, save_history
from abcrl.sequential import observe

ABCRL = [sys.executable, "-m", "abcrl"]


def one_line_exit_2(args: list[str]) -> str:
    proc = subprocess.run([*ABCRL, *args], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    # One line names the problem (argparse puts its usage summary above it).
    lines = [x for x in proc.stderr.splitlines() if "error:" in x or x.startswith("abcrl ")]
    assert len(lines) == 1, proc.stderr
    return lines[0]


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("dir", None, "is a directory, not a data file"),
        ("empty.npz", b"", "not an npz file (an npz is a zip archive)"),
        ("pickle.npz", b"\x80\x04K\x01.", "not an npz file"),
        ("zip.npz", b"PK\x03\x04 but no archive", "not a readable npz file"),
        ("binary.jsonl", b"\xff\xfe\x00garbage", "not UTF-8 text"),
        ("torn.jsonl", b'{"states": [[0, 0]]', "torn.jsonl:1: not JSON"),
        (
            "list.jsonl",
            b"[1, 2]\n",
            "torn" if False else "list.jsonl:1: expected an object per line",
        ),
        ("data.csv", b"a,b\n", "unknown format '.csv'; allowed: .npz, .jsonl"),
    ],
)
@pytest.mark.parametrize("command", ["solve", "run"])
def test_a_bad_data_file_is_one_clear_line_and_exit_2(tmp_path, command, name, content, message):
    path = tmp_path / name
    if content is None:
        path.mkdir()
    else:
        path.write_bytes(content)
    extra = ["--no-journal"] if command == "run" else []
    line = one_line_exit_2([command, "--env", "pendulum", "--data", str(path), *extra])
    assert message in line and line.startswith(f"abcrl {command}: ")


@pytest.mark.parametrize(
    "args",
    [
        ["solve", "--env", "cartpole", "--ndat", "5"],
        ["run", "--env", "cartpole", "--ndat", "5"],
        ["experiment", "offline", "--env", "cartpole", "--out", "x"],
    ],
)
def test_an_unknown_environment_is_named_with_the_allowed_ones(args):
    line = one_line_exit_2(args)
    assert "'cartpole'" in line and "mountain-car" in line and "pendulum" in line


DATA_COMMANDS = [
    ["check", "log.jsonl"],
    ["generate", "--ndat", "2", "--out", "x.npz"],
    ["join", "log.jsonl", "--out", "y.npz"],
]


@pytest.mark.parametrize("command", DATA_COMMANDS)
@pytest.mark.parametrize(
    ("env", "text"),
    [("nosuchmodule:Sim", "No module named 'nosuchmodule'"), ("os:path", "is not a subclass")],
)
def test_a_data_command_whose_simulator_cannot_be_made_says_so_in_one_line(
    tmp_path, command, env, text
):
    paths = [str(tmp_path / c) if "." in c else c for c in command[1:]]
    line = one_line_exit_2(["data", command[0], *paths, "--env", env])
    assert line.startswith(f"abcrl data {command[0]}: --env {env}: ") and text in line


def test_an_empty_out_is_refused_not_taken_as_no_out():
    line = one_line_exit_2(["solve", "--env", "pendulum", "--ndat", "5", "--out", ""])
    assert "argument --out: must be a folder path, got ''" in line


def test_an_interrupted_write_leaves_the_old_file_whole(tmp_path):
    path = tmp_path / "summary.json"
    atomic.write_text(path, json.dumps({"old": True}))
    with pytest.raises(RuntimeError), atomic.atomic_path(path) as tmp:
        tmp.write_text('{"new": tr')  # half written when the "crash" comes
        raise RuntimeError("crash")
    assert json.loads(path.read_text()) == {"old": True}
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]  # no temporary left


def test_a_torn_last_row_is_cut_so_the_next_row_is_not_lost(tmp_path):
    path = tmp_path / "runs.csv"
    row = {c: 0 for c in COLUMNS} | {"env": "pendulum", "statistic": "utility", "theta": "[]"}
    book = RunsFile(path)
    book.add(row | {"run": 0})
    book.close()
    with path.open("a") as f:
        f.write("pendulum,utility,1,1,12")  # a kill in the middle of an append
    book = RunsFile(path)
    assert len(book.done) == 1
    book.add(row | {"run": 2})
    book.close()
    assert sorted(k.run for k in RunsFile(path).done) == [0, 2]


@pytest.mark.parametrize("suffix", [".npz", ".jsonl"])
def test_data_generate_writes_what_solve_draws_and_check_reports_it(tmp_path, suffix):
    from abcrl import envs
    from abcrl.sequential import SolveSettings, observe

    path = tmp_path / f"history{suffix}"
    generate = ["data", "generate", "--env", "mountain-car", "--ndat", "7", "--seed", "4"]
    subprocess.run(
        [*ABCRL, *generate, "--out", str(path)],
        check=True,
        capture_output=True,
        timeout=60,
    )
    out = subprocess.run(
        [*ABCRL, "data", "check", str(path), "--env", "mountain-car", "--json"],
        check=True,
        capture_output=True,
        text=True,
        timeout=60,
    )
    report = json.loads(out.stdout)
    s = SolveSettings()
    drawn = observe(envs.make("mountain-car"), 7, 4, horizon=s.horizon, gamma=s.gamma)
    assert report["episodes"] == 7
    assert report["steps"] == int(drawn.length.sum())
    assert report["mean_utility"] == pytest.approx(float(drawn.utility.mean()), abs=1e-12)


def test_solve_on_a_generated_file_answers_as_solve_drawing_the_same_data(tmp_path):
    """`data generate --seed S` then `solve --data FILE --seed S` is `solve --ndat N --seed S`."""
    path = tmp_path / "history.npz"
    generate = ["data", "generate", "--env", "pendulum", "--ndat", "12", "--seed", "3"]
    subprocess.run([*ABCRL, *generate, "--out", str(path)], check=True, timeout=60)
    job = ["--env", "pendulum", "--seed", "3", "--statistic", "utility", "--nsam", "200"]
    job += ["--nrol", "100", "--eval-episodes", "10", "--json"]
    answers = []
    for source in (["--data", str(path)], ["--ndat", "12"]):
        out = subprocess.run(
            [*ABCRL, "solve", *job, *source], check=True, capture_output=True, timeout=120
        )
        answers.append(json.loads(out.stdout))
    a, b = answers
    assert a["n_dat"] == b["n_dat"] == 12
    # The whole answer, the LSPI baseline's weights too: they differed by ~1e-8, its
    # sums taken in the drawn order (step by step) against the file's (episode by episode).
    del a["seconds"], b["seconds"]
    assert a == b


def test_data_check_names_a_history_of_another_simulator(tmp_path):
    path = tmp_path / "pendulum.jsonl"
    subprocess.run(
        [*ABCRL, "data", "generate", "--env", "pendulum", "--ndat", "3", "--out", str(path)],
        check=True,
        capture_output=True,
        timeout=60,
    )
    line = one_line_exit_2(["data", "check", str(path), "--env", "mountain-car"])
    assert "reward 1 at step 0 is outside mountain-car's range [-1, 0]" in line


def test_episodes_longer_than_the_horizon_are_cut_there_and_the_job_says_so(tmp_path):
    """An episode that ended at step 600 would tell ``ends`` of an end the simulated
    episodes, cut at H = 459, never have: a job uses the first H steps, and says so."""
    import numpy as np

    from abcrl import envs
    from abcrl.files.datafile import load_history, save_history
    from abcrl.sequential import SolveSettings, observe

    sim, s = envs.make("mountain-car"), SolveSettings()
    long = observe(sim, 6, 2, horizon=1000, gamma=s.gamma)
    assert (long.length > s.horizon).sum() >= 3
    path = tmp_path / "long.npz"
    save_history(path, long)
    notes: list[str] = []
    cut = load_history(path, sim, gamma=s.gamma, horizon=s.horizon, notes=notes)
    n_long = int((long.length > s.horizon).sum())
    assert notes == [
        f"{path}: {n_long} of 6 episodes are longer than the horizon H = 459 steps "
        "(γ = 0.99); ABC and LSPI use their first 459 steps, as long as the simulated "
        "episodes they are compared with"
    ]
    assert np.array_equal(cut.length, np.minimum(long.length, s.horizon))
    assert not cut.terminated[long.length > s.horizon].any()
    assert np.array_equal(
        cut.terminated[long.length <= s.horizon], long.terminated[long.length <= s.horizon]
    )
    assert len(cut.transitions) == int(cut.length.sum())
    assert np.all(cut.utility[long.length <= s.horizon] == long.utility[long.length <= s.horizon])
    assert np.all(cut.utility[long.length > s.horizon] > long.utility[long.length > s.horizon])
    whole = load_history(path, sim, gamma=s.gamma)  # no horizon: as logged (data join)
    assert np.array_equal(whole.length, long.length)

    check = ["data", "check", str(path), "--env", "mountain-car", "--json"]
    report = json.loads(subprocess.run([*ABCRL, *check], check=True, capture_output=True,
                                       text=True, timeout=60).stdout)  # fmt: skip
    assert (report["horizon"], report["longer_than_horizon"]) == (459, n_long)
    assert report["job_mean_utility"] == pytest.approx(float(cut.utility.mean()), abs=1e-12)
    assert report["mean_utility"] == pytest.approx(float(long.utility.mean()), abs=1e-12)
    job = ["solve", "--env", "mountain-car", "--data", str(path), "--nsam", "50"]
    job += ["--nrol", "50", "--eval-episodes", "5", "--json"]
    proc = subprocess.run([*ABCRL, *job], check=True, capture_output=True, text=True, timeout=120)
    assert proc.stderr.count("note: ") == 1 and notes[0] in proc.stderr


def test_policies_without_a_version_are_refused_not_read_as_the_random_ones(tmp_path):
    """Found by a new user's trial: an npz with policies and policy arrays but no version
    was read as version 1 (every episode the random policy's), its policies ignored."""
    sim = envs.make("pendulum")
    save_history(tmp_path / "v2.npz", observe(sim, 3, 0, horizon=50, gamma=0.99))
    with np.load(tmp_path / "v2.npz") as z:
        arrays = {k: z[k] for k in z.files if k != "version"}
    np.savez(tmp_path / "noversion.npz", **arrays)
    with pytest.raises(DataFileError, match="array 'policies' but no version"):
        load_history(tmp_path / "noversion.npz", sim, gamma=0.99)
    save_history(tmp_path / "v2.jsonl", observe(sim, 2, 0, horizon=50, gamma=0.99))
    header, *lines = (tmp_path / "v2.jsonl").read_text().splitlines()
    cases = {
        "no header, policy": lines,
        "header without its version": [header.replace('"abcrl_history": 2, ', ""), *lines],
        "version 1 header": [header.replace('"abcrl_history": 2', '"abcrl_history": 1'), *lines],
    }
    said = {
        "no header, policy": "policy indexes the header's policies, and this file has no header",
        "header without its version": "a header needs its version too",
        "version 1 header": "version 1 files have no header line",
    }
    for case, text in cases.items():
        (tmp_path / "x.jsonl").write_text("\n".join(text) + "\n")
        with pytest.raises(DataFileError, match=said[case]):
            load_history(tmp_path / "x.jsonl", sim, gamma=0.99)


def test_nested_json_and_complex_states_are_refused_in_one_line(tmp_path):
    """Found by an attack: [[[…]]] 100,000 deep gave a RecursionError traceback, and an
    npz of complex states was read with their imaginary parts dropped."""
    sim = envs.make("pendulum")
    (tmp_path / "deep.jsonl").write_text("[" * 100_000 + "]" * 100_000 + "\n")
    with pytest.raises(DataFileError, match=r"deep\.jsonl:1: nested too deep"):
        load_history(tmp_path / "deep.jsonl", sim, gamma=0.99)
    save_history(tmp_path / "log.npz", observe(sim, 3, 0, horizon=50, gamma=0.99))
    with np.load(tmp_path / "log.npz") as z:
        arrays = {k: z[k] for k in z.files}
    np.savez(tmp_path / "complex.npz", **{**arrays, "states": arrays["states"] + 0j})
    with pytest.raises(DataFileError, match="states must be real numbers, got complex128"):
        load_history(tmp_path / "complex.npz", sim, gamma=0.99)



GOOD = {"states": [[0.1, 0.0], [0.2, 0.1]], "actions": [1], "rewards": [0.5], "terminal": True}


@pytest.mark.parametrize(
    ("change", "message"),
    [  # each was read without a word: a typo'd policy became the random policy's, etc.
        ({"polcy": 1}, "unknown field 'polcy'; an episode has states, actions, rewards"),
        ({"terminal": None}, "missing field 'terminal'"),  # it was taken as cut short
        ({"rewards": ["0.5"]}, "rewards must be a list of numbers, got '0.5'"),
        ({"rewards": [True]}, "rewards must be a list of numbers, got True"),
        ({"states": [[0.1, True], [0.2, 0.1]]}, "states must be lists of numbers, one a state"),
        ({"actions": [True]}, "actions must be a list of integers, got True"),
        ({"states": [[0.1, 0.0], [0.2]]}, "states must be lists of numbers, one a state, with"),
    ],
)
def test_a_jsonl_episode_with_a_field_misspelt_or_of_the_wrong_kind_is_refused(
    tmp_path, change, message
):
    from abcrl.files.datafile import DataFileError, load_history

    episode = {**GOOD, **change}
    episode = {k: v for k, v in episode.items() if v is not None}
    path = tmp_path / "log.jsonl"
    path.write_text(json.dumps(GOOD) + "\n" + json.dumps(episode) + "\n")
    with pytest.raises(DataFileError, match=re.escape(f"{path}:2: {message}")):
        load_history(path, envs.make("pendulum"), gamma=0.99)


def test_an_npz_whose_arrays_disagree_says_which_ones(tmp_path):
    """lengths one short was blamed on terminal; rewards of shape (56, 1) on the row count."""
    from abcrl.files.datafile import DataFileError, load_history

    arrays = {"states": np.zeros((4, 2)), "actions": np.zeros(2, dtype=np.int64),
              "rewards": np.zeros(2), "lengths": np.array([1, 1]),
              "terminal": np.array([True, True])}  # fmt: skip
    for change, message in (
        ({"terminal": np.array([True, True, False])}, "lengths has 2 entries and terminal 3"),
        ({"rewards": np.zeros((2, 1))}, "rewards must be one number a step, shape"),
    ):
        path = tmp_path / "log.npz"
        np.savez(path, **{**arrays, **change})
        with pytest.raises(DataFileError, match=re.escape(message)):
            load_history(path, envs.make("pendulum"), gamma=0.99)
