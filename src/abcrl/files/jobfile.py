"""Job files (TOML): a whole ABC-LSPI job in one file, checked field by field before any work.

    simulator = "pendulum"              # a registered name, package.module:Class or an entry point
    seed = 0
    n_dat = 100                         # draw N_dat episodes at θ* …
    # data = "history.jsonl"            # … or read a logged history (relative to this file)

    [prior.m]                           # optional, per parameter; default: the simulator's
    dist = "uniform"                    # a scipy.stats name (abcrl.priors.ALLOWED_DISTRIBUTIONS)
    args = { loc = 1.0, scale = 2.0 }

    [statistic]                         # name, delta, n_trj, geometric
    [abc]                               # n_sam, epsilon, max_rounds, early_rejection
    [lspi]                              # n_rol, select_episodes, select_iterates, max_iterations,
                                        # rbf_per_dim
    [evaluation]                        # episodes, horizon

Every error names the file, the field, the value and what is allowed.
Command-line flags override the file (see ``abcrl solve --help``).
"""

from __future__ import annotations

import math
import numbers
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from abcrl import envs
from abcrl.limits import MAX_SEED
from abcrl.lspi import LspiSettings
from abcrl.priors import ALLOWED_DISTRIBUTIONS, IndependentPrior, ParamDistribution, Prior
from abcrl.rejection import AbcSettings
from abcrl.solve import SolveSettings
from abcrl.statistics import STATISTICS


class JobFileError(ValueError):
    """A job file that cannot be used; the message names the field and what is allowed."""


@dataclass
class JobFile:
    simulator: str
    settings: SolveSettings
    prior: Prior | None  # None: the simulator's default
    data: Path | None  # a logged history, resolved against the file's directory
    simulator_config: dict | None = None  # [gymnasium]: θ attributes, bounds, rewards


def _int(v: Any, lo: int = 1) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool) and v >= lo


def _num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _numbers(v: Any) -> bool:
    return isinstance(v, list) and all(_num(x) for x in v)


def _names(v: Any) -> bool:
    return isinstance(v, list) and v and all(isinstance(x, str) and x.isidentifier() for x in v)


# field → (check, what is allowed); top level and per table
_CHECKS: dict[str, dict[str, tuple[Any, str]]] = {
    "": {
        "simulator": (lambda v: isinstance(v, str), "a simulator name"),
        "seed": (lambda v: _int(v, 0) and v <= MAX_SEED, "an integer in 0 … 2⁶³ − 1"),
        "n_dat": (_int, "an integer ≥ 1"),
        "data": (lambda v: isinstance(v, str) and v != "", "a path to a .npz or .jsonl file"),
    },
    "statistic": {
        "name": (lambda v: v in STATISTICS, f"one of {', '.join(STATISTICS)}"),
        "delta": (lambda v: _num(v) and 0 < v < 1, "a number in (0, 1)"),
        "n_trj": (_int, "an integer ≥ 1"),
        "geometric": (lambda v: isinstance(v, bool), "true or false"),
    },
    "abc": {
        "n_sam": (_int, "an integer ≥ 1"),
        "epsilon": (lambda v: _num(v) and v > 0, "a number > 0"),
        "max_rounds": (_int, "an integer ≥ 1"),
        "early_rejection": (lambda v: isinstance(v, bool), "true or false"),
        "accept": (_int, "an integer ≥ 1"),
    },
    "lspi": {
        "n_rol": (_int, "an integer ≥ 1"),
        "select_episodes": (lambda v: _int(v, 0), "an integer ≥ 0"),
        "select_iterates": (lambda v: _int(v, 2), "an integer ≥ 2"),
        "max_iterations": (_int, "an integer ≥ 1"),
        "rbf_per_dim": (_int, "an integer ≥ 1"),
    },
    "evaluation": {
        "episodes": (_int, "an integer ≥ 1"),
        "horizon": (_int, "an integer ≥ 1"),
    },
    "gymnasium": {
        "params": (_names, "a non-empty list of attribute names"),
        "theta_star": (_numbers, "a list of numbers"),
        "low": (_numbers, "a list of numbers"),
        "high": (_numbers, "a list of numbers"),
        "reward_range": (lambda v: _numbers(v) and len(v) == 2 and v[0] < v[1], "[r_min, r_max]"),
        "state_names": (_names, "a list of names, one per observation component"),
    },
}
_TABLES = ("prior", *(t for t in _CHECKS if t))


def load_job(path: str | Path) -> JobFile:
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise JobFileError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise JobFileError(f"{path}: cannot read it ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise JobFileError(f"{path}: not TOML ({exc})") from None
    where = str(path)

    def fail(field: str, value: Any, allowed: str) -> JobFileError:
        hint = ""
        if "integer" in allowed and isinstance(value, float) and value.is_integer():
            hint = f" (TOML reads 1e3 and 1000.0 as floats: write {int(value)})"
        return JobFileError(f"{where}: {field} = {value!r}: must be {allowed}{hint}")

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
            check, allowed = _CHECKS[table][key]
            if not check(value):
                raise fail(full, value, allowed)

    if "simulator" not in top:
        raise JobFileError(f'{where}: simulator is missing (e.g. simulator = "pendulum")')
    if ("n_dat" in top) == ("data" in top):
        raise JobFileError(f"{where}: give exactly one of n_dat (draw the data) and data (a file)")
    try:
        envs.resolve(top["simulator"])
    except ValueError as exc:
        raise JobFileError(f"{where}: simulator = {top['simulator']!r}: {exc}") from None

    st, ab, ls, ev = (values[t] for t in ("statistic", "abc", "lspi", "evaluation"))
    defaults = SolveSettings()
    try:
        settings = SolveSettings(
            n_dat=top.get("n_dat", defaults.n_dat),
            seed=top.get("seed", 0),
            abc=AbcSettings(**{k: ab[k] for k in ab}),
            n_trj=st.get("n_trj", defaults.n_trj),
            n_rol=ls.get("n_rol", defaults.n_rol),
            delta=st.get("delta", defaults.delta),
            statistic=st.get("name", defaults.statistic),
            eval_episodes=ev.get("episodes", defaults.eval_episodes),
            eval_horizon=ev.get("horizon", defaults.eval_horizon),
            geometric=st.get("geometric", False),
            lspi=LspiSettings(**{k: ls[k] for k in ls if k != "n_rol"}),
        )
    except ValueError as exc:  # combinations (limits) no single field can check
        raise JobFileError(f"{where}: {exc}") from None
    data = (path.parent / top["data"]).resolve() if "data" in top else None
    prior = _prior(where, tables.get("prior"))
    gym = values["gymnasium"] or None
    if top["simulator"].startswith(envs.GYM_PREFIX) and not gym:
        raise JobFileError(
            f"{where}: simulator = {top['simulator']!r} needs a [gymnasium] table with "
            'params = ["attribute", …] (the θ it samples)'
        )
    return JobFile(top["simulator"], settings, prior, data, gym)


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
        try:
            param = ParamDistribution(name, spec["dist"], dict(spec.get("args", {})))
            param.frozen()  # its arguments are checked here, where the field is known
            params.append(param)
        except (TypeError, ValueError) as exc:
            raise JobFileError(f"{where}: {field}: {exc}") from None
    return IndependentPrior(params)


def check_prior(prior: Prior | None, sim: envs.Simulator, where: str = "the job") -> Prior | None:
    """A job's prior must name the simulator's parameters, all of them; it is put in θ's order."""
    if prior is None:
        return None
    if isinstance(prior, IndependentPrior) and set(prior.names) == set(sim.param_names):
        by_name = {p.name: p for p in prior.params}
        return IndependentPrior([by_name[n] for n in sim.param_names])
    if tuple(prior.names) != tuple(sim.param_names):
        raise JobFileError(
            f"{where}: [prior] names {', '.join(prior.names)}; {sim.name} has parameters "
            f"{', '.join(sim.param_names)} (give a table for each)"
        )
    return prior
