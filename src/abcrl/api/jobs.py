"""A job from Python keywords, named as the job file's fields (docs/job-files.md).

``abcrl.solve("pendulum", n_dat=100, seed=1, statistic="features", accept=20)``
is the job file ``simulator = "pendulum"`` with those fields: the keywords are
put into the file's tables and checked by the same code that checks a file, so
a bad value is refused with the same line. A first argument ending in
``.toml`` is a job file, and the keywords override its fields.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from abcrl import envs
from abcrl.files.datafile import load_history
from abcrl.files.jobfile import JobFileError, check_model, job_from_doc
from abcrl.priors import Prior
from abcrl.rollout import Episodes
from abcrl.sequential import SolveSettings, check_engine

#: keyword → (table, field) of the job file.
FIELDS: dict[str, tuple[str, str]] = {
    "seed": ("", "seed"),
    "n_dat": ("", "n_dat"),
    "data": ("", "data"),
    "engine": ("", "engine"),
    "statistic": ("statistic", "name"),
    "delta": ("statistic", "delta"),
    "n_trj": ("statistic", "n_trj"),
    "geometric": ("statistic", "geometric"),
    "feature_stride": ("statistic", "feature_stride"),
    "n_sam": ("abc", "n_sam"),
    "epsilon": ("abc", "epsilon"),
    "max_rounds": ("abc", "max_rounds"),
    "early_rejection": ("abc", "early_rejection"),
    "accept": ("abc", "accept"),
    "nearest": ("abc", "nearest"),
    "n_rol": ("lspi", "n_rol"),
    "select_episodes": ("lspi", "select_episodes"),
    "select_iterates": ("lspi", "select_iterates"),
    "max_iterations": ("lspi", "max_iterations"),
    "rbf_per_dim": ("lspi", "rbf_per_dim"),
    "planner": ("planner", "kind"),
    "grid_cells": ("planner", "cells"),
    "grid_samples": ("planner", "samples"),
    "plan_models": ("planner", "models"),
    "fqi_samples": ("fqi", "samples"),
    "fqi_trees": ("fqi", "trees"),
    "fqi_min_leaf": ("fqi", "min_leaf"),
    "fqi_refits": ("fqi", "refits"),
    "sampler": ("abc", "sampler"),
    "smc_population": ("smc", "population"),
    "smc_quantile": ("smc", "quantile"),
    "smc_generations": ("smc", "generations"),
    "smc_epsilon": ("smc", "epsilon"),
    "smc_budget": ("smc", "budget"),
    "smc_min_acceptance": ("smc", "min_acceptance"),
    "smc_kernel": ("smc", "kernel"),
    "eval_episodes": ("evaluation", "episodes"),
    "eval_horizon": ("evaluation", "horizon"),
}
#: keywords that are whole tables: [gymnasium] and [prior.NAME] (or a Prior object).
TABLES = ("gymnasium", "prior")


@dataclass(frozen=True)
class Job:
    """What a job needs, made and checked: simulator, settings, prior, data (or None)."""

    sim: envs.Simulator
    settings: SolveSettings
    prior: Prior | None
    data: Episodes | None


def make_job(
    simulator: str | Path, fields: Mapping[str, Any], caller: str = "abcrl.solve"
) -> Job:
    """The job of ``simulator`` (a name or a job file) with ``fields``; ValueError if bad.
    ``caller``: the call an error names when there is no job file to name."""
    doc, where, base, prior = _doc(simulator, fields, caller)
    job = job_from_doc(doc, where, base)
    settings = job.settings
    try:
        sim = envs.make(job.simulator, config=job.simulator_config)
    except ImportError as exc:
        raise ValueError(f"{where}: simulator {job.simulator!r} cannot be made: {exc}") from None
    prior = check_model(sim, prior if prior is not None else job.prior, settings, where)
    data = None
    if job.data is not None:
        data = load_history(job.data, sim, gamma=settings.gamma, horizon=settings.horizon)
        settings = replace(settings, n_dat=int(data.utility.size))
    try:
        check_engine(sim, settings, data)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    return Job(sim, settings, prior, data)


def _plain(value: Any) -> Any:
    """numpy's scalars as Python's, as a job file's TOML gives them: np.int64(5) and
    np.True_ were taken and refused by turns."""
    return value.item() if isinstance(value, np.generic) else value


def _doc(
    simulator: str | Path, fields: Mapping[str, Any], caller: str
) -> tuple[dict, str, Path, Prior | None]:
    """The job file's tables with ``fields`` put in; where errors point; data's base folder;
    a Prior object given as ``prior`` (a table of [prior.NAME] goes into the tables)."""
    unknown = sorted(set(fields) - set(FIELDS) - set(TABLES))
    if unknown:
        raise TypeError(
            f"unknown keyword {unknown[0]!r}; allowed: {', '.join([*FIELDS, *TABLES])}"
        )
    if not isinstance(simulator, str | Path):
        raise TypeError(
            f"the simulator must be a name (e.g. 'pendulum', 'module:Class') or a job file's "
            f"path, got {simulator!r}"
        )
    text = str(simulator)
    if text.endswith(".toml"):
        path = Path(text)
        try:
            doc = tomllib.loads(path.read_text())
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise JobFileError(f"{path}: cannot read it as TOML ({exc})") from None
        where, base = str(path), path.parent
    else:
        doc, where, base = {"simulator": text}, f"{caller}({text!r})", Path.cwd()
    prior = None
    for key, value in fields.items():
        if key == "prior" and isinstance(value, Prior):
            prior = value
        elif key in TABLES:
            if not isinstance(value, Mapping):
                kind = "a dict of [prior.NAME] tables, or a Prior" if key == "prior" else "a dict"
                raise TypeError(f"{key} must be {kind}, got {type(value).__name__}")
            doc[key] = dict(value)
        elif key == "data" and not isinstance(value, (str, Path)):
            raise TypeError(f"data must be a path to a log (.npz or .jsonl), got {value!r}")
        else:
            table, field = FIELDS[key]
            target = doc if not table else doc.setdefault(table, {})
            target[field] = str(value) if key == "data" else _plain(value)
    if "data" in fields and "n_dat" in fields:
        raise ValueError(f"{where}: give exactly one of n_dat (draw the data) and data (a log)")
    if "data" in fields:
        doc.pop("n_dat", None)  # a keyword replaces the job file's source of data
    elif "n_dat" in fields:
        doc.pop("data", None)
    elif "n_dat" not in doc and "data" not in doc:
        doc["n_dat"] = SolveSettings().n_dat
    return doc, where, base, prior
