"""Job files (TOML): a whole ABC-LSPI job in one file, checked field by field before any work.

    simulator = "pendulum"              # a registered name, package.module:Class or an entry point
    seed = 0
    n_dat = 100                         # draw N_dat episodes at θ* …
    # data = "history.jsonl"            # … or read a logged history (relative to this file)
    # engine = "fast"                   # what simulates the tickets (default "reference")

    [prior.m]                           # optional, per parameter; default: the simulator's
    dist = "uniform"                    # a scipy.stats name (abcrl.priors.ALLOWED_DISTRIBUTIONS)
    args = { loc = 1.0, scale = 2.0 }

    [statistic]                         # name, delta, n_trj, geometric, feature_stride
    [abc]                               # n_sam, epsilon, max_rounds, early_rejection,
                                        # accept, nearest, sampler ("rejection" or "smc")
    [smc]                               # population, quantile, generations, epsilon, budget,
                                        # min_acceptance, kernel (with sampler = "smc")
    [lspi]                              # n_rol, select_episodes, select_iterates, max_iterations,
                                        # rbf_per_dim
    [planner]                           # kind ("lspi", "value-iteration" or "fqi"),
                                        # models (K), and the grid's cells, samples
    [fqi]                               # samples, trees, min_leaf, refits (kind = "fqi")
    [evaluation]                        # episodes, horizon

Every error names the file, the field, the value and what is allowed.
Command-line flags override the file (see ``abcrl solve --help``).
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from abcrl import envs
from abcrl.allow import MODULE
from abcrl.auto_stride import stride_setting
from abcrl.checks import BadValue, check_choice, check_int, check_real
from abcrl.envs import contract
from abcrl.forest import MAX_TREES
from abcrl.fqi import FqiSettings
from abcrl.kernels.engine import ENGINES
from abcrl.limits import MAX_PLAN_MODELS, MAX_PLAN_TRANSITIONS, MAX_SEED
from abcrl.lspi import MAX_LSPI_ITERATIONS, MAX_RBF_PER_DIM, LspiSettings
from abcrl.planning import PLANNERS
from abcrl.priors import ALLOWED_DISTRIBUTIONS, IndependentPrior, ParamDistribution, Prior
from abcrl.rejection import AbcSettings
from abcrl.sequential import SAMPLERS, SolveSettings
from abcrl.smc import KERNELS, SmcSettings
from abcrl.statistics import STATISTICS
from abcrl.tickets import check_model_work
from abcrl.value_iteration import GridSettings


class JobFileError(ValueError):
    """A job file that cannot be used; the message names the field and what is allowed."""


@dataclass
class JobFile:
    simulator: str
    settings: SolveSettings
    prior: Prior | None  # None: the simulator's default
    data: Path | None  # a logged history, resolved against the file's directory
    simulator_config: dict | None = None  # [gymnasium]: θ attributes, bounds, rewards


def _num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _numbers(v: Any) -> bool:
    return isinstance(v, list) and all(_num(x) for x in v)


def _names(v: Any) -> bool:
    return isinstance(v, list) and v and all(isinstance(x, str) and x.isidentifier() for x in v)


def _where(ok, allowed: str):
    """A check from a predicate: BadValue saying ``allowed`` when ``ok(value)`` is false."""

    def check(v: Any) -> None:
        if not ok(v):
            raise BadValue("value", v, allowed)

    return check


def _int(low: int = 1, high: int | None = None):
    return lambda v: check_int("value", v, low=low, high=high)


def _real(**bounds):
    return lambda v: check_real("value", v, **bounds)


_BOOL = _where(lambda v: isinstance(v, bool), "true or false")
_LIST = _where(_numbers, "a list of numbers")

# field → a check that raises BadValue (abcrl.checks, as the settings and flags use);
# top level and per table. The settings check the values again, and the limits.
_CHECKS: dict[str, dict[str, Any]] = {
    "": {
        "simulator": _where(lambda v: isinstance(v, str), "a simulator name"),
        "seed": _int(0, MAX_SEED),
        "n_dat": _int(),
        "data": _where(lambda v: isinstance(v, str) and v != "", "a path to a .npz or .jsonl file"),
        "engine": lambda v: check_choice("value", v, ENGINES),
    },
    "statistic": {
        "name": lambda v: check_choice("value", v, STATISTICS),
        "delta": _real(low=0, high=1, low_open=True, high_open=True),
        "n_trj": _int(),
        "geometric": _BOOL,
        "feature_stride": stride_setting,
    },
    "abc": {
        "n_sam": _int(),
        "epsilon": _real(low=0, low_open=True),
        "max_rounds": _int(),
        "early_rejection": _BOOL,
        "accept": _int(),
        "nearest": _BOOL,
        "sampler": lambda v: check_choice("value", v, SAMPLERS),
    },
    "smc": {
        "population": _int(2),
        "quantile": _real(low=0, high=1, low_open=True, high_open=True),
        "generations": _int(1, 1000),
        "epsilon": _real(low=0),
        "budget": _int(0),
        "min_acceptance": _real(low=0, high=1, low_open=True),
        "kernel": lambda v: check_choice("value", v, KERNELS),
    },
    "lspi": {
        "n_rol": _int(),
        "select_episodes": _int(0),
        "select_iterates": _int(2, MAX_LSPI_ITERATIONS),
        "max_iterations": _int(1, MAX_LSPI_ITERATIONS),
        "rbf_per_dim": _int(1, MAX_RBF_PER_DIM),
    },
    "planner": {
        "kind": lambda v: check_choice("value", v, PLANNERS),
        "cells": _int(2),
        "samples": _int(),
        "models": _int(1, MAX_PLAN_MODELS),
    },
    "fqi": {
        "samples": _int(1, MAX_PLAN_TRANSITIONS),
        "trees": _int(1, MAX_TREES),
        "min_leaf": _int(),
        "refits": _int(1, 1000),
    },
    "evaluation": {
        "episodes": _int(),
        "horizon": _int(),
    },
    "gymnasium": {
        "params": _where(_names, "a non-empty list of attribute names"),
        "theta_star": _LIST,
        "low": _LIST,
        "high": _LIST,
        "reward_range": _where(
            lambda v: _numbers(v) and len(v) == 2 and v[0] < v[1], "[r_min, r_max]"
        ),
        "state_names": _where(_names, "a list of names, one per state component"),
        "derive": _where(
            lambda v: isinstance(v, dict) and all(isinstance(x, str) for x in v.values()),
            'a table of attribute = "formula over θ names", e.g. total_mass = "1.0 + masspole"',
        ),
        "vector": _BOOL,
        "module": _where(
            lambda v: isinstance(v, str) and re.fullmatch(MODULE, v) is not None,
            'a module name, e.g. "myenvs" (imported before gymnasium.make: it registers '
            "the environment)",
        ),
    },
}
_TABLES = ("prior", *(t for t in _CHECKS if t))


def load_job(
    path: str | Path,
    overrides: Mapping[str, Any] | None = None,
    *,
    simulator: str | None = None,
    data_given: bool = False,
    flag_hints: bool = False,
) -> JobFile:
    """The job file at ``path``; ``overrides`` (settings paths such as ``"abc.n_sam"`` →
    values: the command line's flags) replace its fields before the settings are judged,
    so a combination the flags make valid is not refused for the file's half of it.
    Likewise ``simulator`` (--env) replaces the file's, which may then leave it out, and
    ``data_given`` (--ndat or --data) lets the file leave out both n_dat and data (a file
    that gives both is still refused); ``flag_hints``: errors name those flags too."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise JobFileError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise JobFileError(f"{path}: cannot read it ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise JobFileError(f"{path}: not TOML ({exc})") from None
    return job_from_doc(
        doc, str(path), path.parent, overrides, simulator=simulator, data_given=data_given,
        flag_hints=flag_hints,
    )  # fmt: skip


def job_from_doc(
    doc: dict[str, Any],
    where: str,
    base: Path,
    overrides: Mapping[str, Any] | None = None,
    *,
    simulator: str | None = None,
    data_given: bool = False,
    flag_hints: bool = False,
) -> JobFile:
    """A job file's tables (parsed TOML, or the same from Python) checked; errors name
    ``where``, and ``data`` is taken relative to the folder ``base``. ``simulator`` and
    ``data_given``: what the command line gives instead (:func:`load_job`);
    ``flag_hints``: a missing field's error names those flags too."""

    def fail(field: str, value: Any, allowed: str) -> JobFileError:
        hint = ""
        if "integer" in allowed and isinstance(value, float) and value.is_integer():
            if where.endswith(".toml"):
                hint = f" (TOML reads 1e3 and 1000.0 as floats: write {int(value)})"
            else:  # a keyword from Python: a float as it was written
                hint = f" (a float: give {int(value)})"
        shown = ("true" if value else "false") if isinstance(value, bool) else repr(value)
        return JobFileError(f"{where}: {field} = {shown}: must be {allowed}{hint}")

    top = {k: v for k, v in doc.items() if not isinstance(v, dict)}
    tables = {k: v for k, v in doc.items() if isinstance(v, dict)}
    for key in top:
        if key not in _CHECKS[""]:
            raise JobFileError(
                f"{where}: unknown field {key!r}; allowed: {', '.join(_CHECKS[''])} "
                f"and the tables [{'], ['.join(_TABLES)}]"
            )
    for name in tables:
        if name not in _TABLES:
            raise JobFileError(f"{where}: unknown table [{name}]; allowed: {', '.join(_TABLES)}")
    values: dict[str, dict[str, Any]] = {"": top, **{t: tables.get(t, {}) for t in _CHECKS if t}}
    for table, fields in values.items():
        for key, value in fields.items():
            full = f"{table}.{key}" if table else key
            if key not in _CHECKS[table]:
                raise JobFileError(
                    f"{where}: unknown field {full!r}; allowed in [{table}]: "
                    f"{', '.join(_CHECKS[table])}"
                )
            try:
                _CHECKS[table][key](value)
            except BadValue as exc:
                raise fail(full, value, exc.allowed) from None

    if simulator is None and "simulator" not in top:
        raise JobFileError(f'{where}: simulator is missing (e.g. simulator = "pendulum")'
                           + (" (or --env)" if flag_hints else ""))  # fmt: skip
    if ("n_dat" in top and "data" in top) or not (data_given or "n_dat" in top or "data" in top):
        raise JobFileError(f"{where}: give exactly one of n_dat (draw the data) and data (a file)"
                           + (" (or --ndat/--data)" if flag_hints else ""))  # fmt: skip
    if simulator is None:  # the command line's is judged where it is made
        try:
            envs.resolve(top["simulator"])
        except ValueError as exc:
            raise JobFileError(f"{where}: simulator = {top['simulator']!r}: {exc}") from None
    simulator = simulator if simulator is not None else top["simulator"]

    st, ab, ls, ev, pl, sm, fq = (
        values[t] for t in ("statistic", "abc", "lspi", "evaluation", "planner", "smc", "fqi")
    )
    defaults = SolveSettings()
    fields: dict[str, Any] = {
        "n_dat": top.get("n_dat", defaults.n_dat),
        "seed": top.get("seed", 0),
        "engine": top.get("engine", defaults.engine),
        "n_trj": st.get("n_trj", defaults.n_trj),
        "n_rol": ls.get("n_rol", defaults.n_rol),
        "delta": st.get("delta", defaults.delta),
        "statistic": st.get("name", defaults.statistic),
        "eval_episodes": ev.get("episodes", defaults.eval_episodes),
        "eval_horizon": ev.get("horizon", defaults.eval_horizon),
        "geometric": st.get("geometric", False),
        "feature_stride": stride_setting(st.get("feature_stride", "auto")),
        "abc": {k: v for k, v in ab.items() if k != "sampler"},
        "sampler": ab.get("sampler", defaults.sampler),
        "smc": dict(sm),
        "lspi": {k: ls[k] for k in ls if k != "n_rol"},
        "planner": pl.get("kind", defaults.planner),
        "grid": {k: pl[k] for k in pl if k not in ("kind", "models")},
        "plan_models": pl.get("models", defaults.plan_models),
        "fqi": dict(fq),
    }
    for path, value in (overrides or {}).items():  # the flags, before anything is judged
        part, _, name = path.rpartition(".")
        (fields[part] if part else fields)[name] = value
    try:
        abc, lspi = AbcSettings(**fields.pop("abc")), LspiSettings(**fields.pop("lspi"))
        grid, smc = GridSettings(**fields.pop("grid")), SmcSettings(**fields.pop("smc"))
        fqi = FqiSettings(**fields.pop("fqi"))
        settings = SolveSettings(**fields, abc=abc, lspi=lspi, grid=grid, smc=smc, fqi=fqi)
    except ValueError as exc:  # combinations (limits) no single field can check
        flags = " with the flags given" if overrides else ""
        raise JobFileError(f"{where}{flags}: {exc}") from None
    data = (Path(base) / top["data"]).resolve() if "data" in top else None
    prior = _prior(where, tables.get("prior"))
    gym = values["gymnasium"] or None
    if "gymnasium" in tables and not simulator.startswith(envs.GYM_PREFIX):  # even empty
        raise JobFileError(
            f"{where}: a [gymnasium] table configures a gymnasium:ID simulator, not "
            f"{simulator!r}: remove it"
        )
    if simulator.startswith(envs.GYM_PREFIX) and not gym:
        raise JobFileError(
            f"{where}: simulator = {simulator!r} needs a [gymnasium] table with "
            'params = ["attribute", …] (the θ it samples)'
        )
    return JobFile(simulator, settings, prior, data, gym)


def _prior(where: str, table: dict | None) -> Prior | None:
    if not table:
        return None
    params = []
    for name, spec in table.items():
        field = f"prior.{name}"
        if not isinstance(spec, dict) or set(spec) - {"dist", "args"} or "dist" not in spec:
            raise JobFileError(
                f"{where}: {field} must be a table with dist (and args), "
                f'e.g. [prior.{name}] dist = "uniform", args = {{ loc = 0, scale = 1 }}'
            )
        if spec["dist"] not in ALLOWED_DISTRIBUTIONS:
            raise JobFileError(
                f"{where}: {field}.dist = {spec['dist']!r}: must be one of "
                f"{', '.join(ALLOWED_DISTRIBUTIONS)}"
            )
        args = spec.get("args", {})
        if not isinstance(args, dict):
            raise JobFileError(
                f"{where}: {field}.args = {args!r}: must be a table of the distribution's "
                "arguments by name, e.g. args = { loc = 0.05, scale = 0.1 }"
            )
        try:
            param = ParamDistribution(name, spec["dist"], dict(args))
            param.frozen()  # its arguments are checked here, where the field is known
            params.append(param)
        except (TypeError, ValueError) as exc:
            raise JobFileError(f"{where}: {field}: {exc}") from None
    return IndependentPrior(params)


def check_model(
    sim: envs.Simulator,
    prior: Prior | None,
    settings: SolveSettings,
    where: str | None = None,
    plans_here: bool = True,
) -> Prior | None:
    """Everything about a job's model that can be refused before any work, in one line each
    (``where``: the job file, or how the job was given): the simulator's declarations, its
    prior (put in θ's order, which is returned), the work a ticket can cost, and the
    simulator's contract on a few rows. ``abcrl solve/run/online`` and ``abcrl.solve`` alike;
    ``plans_here`` is False for a job given to a running cluster's planners."""
    contract.declarations(sim)  # before anything reads them (the default prior, θ*)
    prior = check_prior(prior, sim, where or "the job")
    try:  # a prior that can draw a non-model, tickets of unbounded work, a grid too large
        check_model_work(sim, prior or sim.default_prior(), settings.n_trj, settings.horizon)
        settings.check_planning(sim, prior, plans_here)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}" if where else str(exc)) from None
    contract.check(sim, prior)  # a simulator that breaks its interface
    return prior


def check_prior(prior: Prior | None, sim: envs.Simulator, where: str = "the job") -> Prior | None:
    """A job's prior must name the simulator's parameters, all of them; it is put in θ's order."""
    if prior is None:
        return None
    if isinstance(prior, IndependentPrior) and set(prior.names) == set(sim.param_names):
        by_name = {p.name: p for p in prior.params}
        return IndependentPrior([by_name[n] for n in sim.param_names])
    if tuple(prior.names) != tuple(sim.param_names):
        missing = [n for n in sim.param_names if n not in prior.names]
        extra = [n for n in prior.names if n not in sim.param_names]
        said = "; ".join(
            ([f"no [prior.NAME] table for {', '.join(missing)}"] if missing else [])
            + ([f"{', '.join(extra)} not among them"] if extra else [])
        )
        raise JobFileError(
            f"{where}: the prior must give every parameter of {sim.name} "
            f"({', '.join(sim.param_names)}) a table: {said or 'they are out of order'}"
        )
    return prior
