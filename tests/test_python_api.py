"""docs/python.md, run block by block as a notebook user would, in a fresh folder."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import pytest

import abcrl

DOC = (Path(__file__).resolve().parents[1] / "docs" / "python.md").read_text()
BLOCKS = re.findall(r"```python\n(.*?)```", DOC, re.S)


def test_the_python_page_runs_as_written(tmp_path, monkeypatch, capsys):
    """Including the save/load round trip and the 2-sampler cluster's equal answer."""
    pytest.importorskip("matplotlib")
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    for block in BLOCKS:
        exec(compile(block, "docs/python.md", "exec"), scope)
    out = capsys.readouterr().out
    assert out.startswith("<Result pendulum seed=1: Posterior(20 θ: m=")
    assert "abc.n_sam = 0: must be an integer ≥ 1" in out
    assert (tmp_path / "pendulum-run" / "result.json").is_file()
    assert (tmp_path / "marginals.png").stat().st_size > 1000


def test_unknown_keywords_are_refused_naming_the_allowed_ones():
    with pytest.raises(TypeError, match=r"unknown keyword 'nsam'; allowed: seed, n_dat"):
        abcrl.solve("pendulum", nsam=10)


def test_saving_over_an_earlier_run_needs_force(tmp_path):
    result = abcrl.solve("pendulum", n_dat=5, n_sam=50, accept=5, nearest=True, n_rol=50,
                         eval_episodes=5, statistic="utility")  # fmt: skip
    result.save(tmp_path / "a")
    with pytest.raises(ValueError, match="holds an earlier run"):
        result.save(tmp_path / "a")
    result.save(tmp_path / "a", force=True)
    loaded = abcrl.load(tmp_path / "a")
    loaded.save(tmp_path / "b")  # a loaded result saves too: the same folder
    assert abcrl.load(tmp_path / "b") == result
    assert "ticket" not in repr(result) and len(repr(result)) < 400


def test_junk_keywords_and_hand_edited_folders_are_refused_naming_what(tmp_path):
    with pytest.raises(TypeError, match=r"prior must be a dict of .prior.NAME. tables, or a Prior"):
        abcrl.solve("pendulum", prior="junk")
    with pytest.raises(TypeError, match="data must be a path to a log"):
        abcrl.solve("pendulum", data=None)
    with pytest.raises(ValueError, match=r"give exactly one of n_dat .* and data"):
        abcrl.solve("pendulum", n_dat=5, data="log.jsonl")
    with pytest.raises(ValueError, match=r"^abcrl.online\('pendulum'\): .*feature_stride"):
        abcrl.online("pendulum", rounds=1, episodes=5, feature_stride=0)  # its own name
    result = abcrl.solve("pendulum", n_dat=5, n_sam=50, accept=5, nearest=True, n_rol=50,
                         eval_episodes=5, statistic="utility")  # fmt: skip
    result.save(tmp_path / "a")
    (tmp_path / "a" / "result.json").write_text("[]")
    with pytest.raises(ValueError, match="unreadable: its files do not hold a result"):
        abcrl.load(tmp_path / "a")
    with pytest.raises(ValueError, match=r"not a folder; give one that result\.save"):
        abcrl.load(tmp_path / "nowhere")


def test_the_diagnostics_warnings_reach_python_as_warnings():
    from abcrl.api.results import DiagnosticsWarning

    with pytest.warns(DiagnosticsWarning, match="the statistic does not discriminate"):
        abcrl.solve("pendulum", n_dat=20, statistic="hoeffding", n_sam=100, n_rol=50,
                    eval_episodes=5)  # fmt: skip


def test_results_are_equal_when_their_answers_are_and_to_dict_is_a_copy():
    """Two runs of one job compared False (their seconds differ), and editing to_dict()'s
    dict changed the result's values."""
    kw = dict(n_dat=5, seed=1, n_sam=50, nearest=True, accept=3, n_rol=50, eval_episodes=5,
              statistic="utility")  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a, b = abcrl.solve("pendulum", **kw), abcrl.solve("pendulum", **kw)
        other = abcrl.solve("pendulum", **{**kw, "seed": 2})
    assert a == b and a != other
    d = a.to_dict()
    d["values"]["abc_lspi"] = -1.0
    assert a.values["abc_lspi"] != -1.0 and a == b


def test_numpy_scalars_are_taken_as_python_numbers_and_bad_arguments_say_what_is_allowed():
    """nearest=np.True_ was refused while np.int64 passed; LocalCluster refused np.int64(1)
    and gave 'int object is not iterable' for allow=5; solve(None) said simulator 'None'."""
    import numpy as np

    from abcrl.api.jobs import make_job

    job = make_job("pendulum", {"n_dat": np.int64(5), "nearest": np.True_, "accept": np.int64(3)})
    assert job.settings.abc.nearest is True and job.settings.n_dat == 5
    abcrl.LocalCluster(samplers=np.int64(1))  # not started: its workers start on `with`
    with pytest.raises(TypeError, match="allow must be a module name or a list of them, got 5"):
        abcrl.LocalCluster(allow=5)
    with pytest.raises(TypeError, match=r"the simulator must be a name .* got None"):
        abcrl.solve(None)


def test_save_and_load_say_what_they_take():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = abcrl.solve("pendulum", n_dat=5, n_sam=50, nearest=True, accept=3, n_rol=50,
                             eval_episodes=5, statistic="utility")  # fmt: skip
    for call in (lambda: abcrl.load(None), lambda: result.save(None)):
        with pytest.raises(TypeError, match="takes a folder's path"):
            call()
    with pytest.raises(TypeError, match="force must be True or False, got 'yes'"):
        result.save("somewhere", force="yes")
