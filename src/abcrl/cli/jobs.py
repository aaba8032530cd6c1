"""From a command line to a job: flags, or a job file with flags over it, or the journal.

The job options default to SUPPRESS (abcrl.cli.options), so ``given(args)`` is
exactly what the user typed: each given flag overrides one setting of the job
file (or of the defaults) through :data:`OVERRIDES`, and with ``--resume`` a
given flag must equal the journaled setting.
"""

from __future__ import annotations

import argparse
import hashlib
import operator
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

from abcrl import envs
from abcrl.cli import options
from abcrl.files.datafile import DataFileError, load_history
from abcrl.files.jobfile import check_model, load_job
from abcrl.files.journal import Journal, JournaledJob, JournalError
from abcrl.priors import prior_from_spec
from abcrl.rollout import Episodes
from abcrl.sequential import SolveSettings, check_engine, logged_policies


class UsageError(ValueError):
    """A job that cannot start as asked (exit code 2)."""


def given(args: argparse.Namespace, dest: str) -> bool:
    return dest in vars(args)


def _as_given(value: Any) -> Any:
    return value


#: dest → the setting it overrides ("abc.n_sam": a field of a part) and how its value
#: becomes the setting's.
OVERRIDES: dict[str, tuple[str, Callable[[Any], Any]]] = {
    "seed": ("seed", _as_given),
    "ndat": ("n_dat", _as_given),
    "nsam": ("abc.n_sam", _as_given),
    "epsilon": ("abc.epsilon", _as_given),
    "max_rounds": ("abc.max_rounds", _as_given),
    "no_early_rejection": ("abc.early_rejection", operator.not_),
    "accept": ("abc.accept", _as_given),
    "nearest": ("abc.nearest", _as_given),
    "ntrj": ("n_trj", _as_given),
    "nrol": ("n_rol", _as_given),
    "delta": ("delta", _as_given),
    "statistic": ("statistic", _as_given),
    "geometric": ("geometric", _as_given),
    "feature_stride": ("feature_stride", _as_given),
    "engine": ("engine", _as_given),
    "eval_episodes": ("eval_episodes", _as_given),
    "lspi_select": ("lspi.select_episodes", _as_given),
    "lspi_select_iterates": ("lspi.select_iterates", _as_given),
    "planner": ("planner", _as_given),
    "grid_cells": ("grid.cells", _as_given),
    "grid_samples": ("grid.samples", _as_given),
    "plan_models": ("plan_models", _as_given),
    "fqi_samples": ("fqi.samples", _as_given),
    "fqi_trees": ("fqi.trees", _as_given),
    "fqi_min_leaf": ("fqi.min_leaf", _as_given),
    "fqi_refits": ("fqi.refits", _as_given),
    "sampler": ("sampler", _as_given),
    "smc_population": ("smc.population", _as_given),
    "smc_quantile": ("smc.quantile", _as_given),
    "smc_generations": ("smc.generations", _as_given),
    "smc_epsilon": ("smc.epsilon", _as_given),
    "smc_budget": ("smc.budget", _as_given),
    "smc_min_acceptance": ("smc.min_acceptance", _as_given),
    "smc_kernel": ("smc.kernel", _as_given),
}


def overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The job flags given, as settings paths ("abc.n_sam") → the settings' values."""
    out = {}
    for dest, (path, convert) in OVERRIDES.items():
        if given(args, dest):
            out[path] = convert(getattr(args, dest))
    return out


def apply_flags(settings: SolveSettings, flags: dict[str, Any]) -> SolveSettings:
    """``settings`` with the flags (dest → value) applied all at once: only the whole
    result is checked, so no flag is judged beside a value another flag replaces."""
    top: dict[str, Any] = {}
    parts: dict[str, dict[str, Any]] = {}
    for dest, value in flags.items():
        path, convert = OVERRIDES[dest]
        part, _, name = path.rpartition(".")
        (parts.setdefault(part, {}) if part else top)[name] = convert(value)
    for part, changes in parts.items():
        top[part] = replace(getattr(settings, part), **changes)
    return replace(settings, **top) if top else settings


def with_flags(settings: SolveSettings, args: argparse.Namespace) -> SolveSettings:
    """``settings`` with every job flag that was given applied."""
    return apply_flags(settings, {d: getattr(args, d) for d in OVERRIDES if given(args, d)})


def check_job_source(args: argparse.Namespace, alternatives: str) -> None:
    """A job comes from a file, or from --env with exactly one of --ndat and --data."""
    ndat, data = given(args, "ndat"), given(args, "data")
    if args.job:
        if ndat and data:
            args.error("give at most one of --ndat N and --data FILE")
    elif not given(args, "env"):
        args.error(f"the following arguments are required: --env (or {alternatives})")
    elif ndat == data:
        args.error("give exactly one of --ndat N (draw the data) and --data FILE")


def resolve_job(args: argparse.Namespace):
    """(simulator, settings, prior, data, data file) ready to run; N_dat from the data file.

    Raises ValueError (a job-file field, a limit, a name, a data file) with one line.
    """
    if args.job:
        job = load_job(  # the flags judged with the file, not after
            args.job,
            overrides(args),
            simulator=args.env if given(args, "env") else None,
            data_given=given(args, "ndat") or given(args, "data"),
            flag_hints=True,
        )
        settings, prior, config = job.settings, job.prior, job.simulator_config
        env = args.env if given(args, "env") else job.simulator
        data_file = args.data if given(args, "data") else None if given(args, "ndat") else job.data
        data_file = str(data_file) if data_file else None
    else:
        # With --data the file's episode count replaces N_dat (below).
        settings = with_flags(SolveSettings(n_dat=1), args)
        env, prior, config, data_file = args.env, None, None, getattr(args, "data", None)
    # A problem with what the job file named is said with the file and the field.
    env_in_file = bool(args.job) and not given(args, "env")
    data_in_file = bool(args.job) and not (given(args, "data") or given(args, "ndat"))
    try:
        sim = envs.make(env, config=config)
    except ValueError as exc:
        if not env_in_file:
            raise
        raise ValueError(f"{args.job}: simulator = {env!r}: {exc}") from None
    # Given to a running cluster (--connect), its planners plan: not this machine.
    plans_here = not getattr(args, "connect", None)
    prior = check_model(sim, prior, settings, str(args.job) if args.job else None, plans_here)
    data, notes = None, []
    if data_file:
        try:
            data = load_data(data_file, sim, settings, notes)
        except ValueError as exc:
            if not data_in_file:
                raise
            raise ValueError(
                f"{args.job}: data: {exc} (the path is taken relative to the job file's folder)"
            ) from None
        settings = replace(settings, n_dat=int(data.utility.size))
        try:  # e.g. fewer simulated episodes per ticket than logged policies
            logged_policies(sim, data, settings.n_trj)
        except ValueError as exc:
            raise ValueError(f"{data_file}: {exc}") from None
    check_engine(sim, settings, data)  # e.g. --engine fast with a gymnasium simulator
    say_notes(notes)
    return sim, settings, prior, data, data_file


def _leaves(d: dict, prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_leaves(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def resume_conflict(
    args: argparse.Namespace, settings: SolveSettings, what: str = "job"
) -> str | None:
    """Why the job flags given with ``--resume`` cannot apply, or None if each equals the journal's.

    A resumed job runs with its journaled settings: a flag that would change
    one is refused rather than silently ignored (the cluster-side options,
    ``--out`` and the like are not job settings and may differ).
    """
    old = _leaves(settings.to_dict())
    for dest in OVERRIDES:
        if not given(args, dest):
            continue
        value = getattr(args, dest)
        try:
            new = _leaves(apply_flags(settings, {dest: value}).to_dict())
        except ValueError as exc:  # a flag the journaled settings cannot take at all
            option = "--" + dest.replace("_", "-")
            return (
                f"{option} {value} cannot apply to {what} {args.resume}'s "
                "journaled settings "
                f"({exc}); --resume runs the {what} as journaled: drop the flag"
            )
        changed = [f"{k} = {old[k]!r}" for k in old if new.get(k) != old[k]]
        if changed:
            option = "--" + dest.replace("_", "-")
            shown = option if isinstance(value, bool) else f"{option} {value}"
            return (
                f"{shown} differs from {what} {args.resume}'s journaled setting "
                f"({', '.join(changed)}); --resume runs the {what} as journaled: drop the flag"
            )
    return None


@dataclass
class JobToRun:
    sim: object
    settings: SolveSettings | None
    data: object
    record: dict  # what the journal keeps to start it again
    resume: JournaledJob | None = None
    finished: dict | None = None  # the result, when a resumed job had already finished
    prior: object = None  # None: the simulator's default


def job_to_run(args: argparse.Namespace, journal: Journal | None) -> JobToRun:
    """The job from the command line (flags, or a job file and flags), or the journal (--resume)."""
    if args.resume:
        return _resumed(args, journal)
    try:
        sim, settings, prior, data, data_path = resolve_job(args)
    except ValueError as exc:  # job-file fields, limits, names, data files
        raise UsageError(str(exc)) from None
    data_file = None
    if data_path:
        data_file = {"path": os.path.abspath(data_path), "sha256": file_sha256(data_path)}
    record = {
        "env": envs.spec_of(sim),
        "settings": settings.to_dict(),
        "data": data_file,
        "prior": None if prior is None else prior.to_spec(),
        "simulator_config": envs.config_of(sim),
    }
    return JobToRun(sim, settings, data, record, prior=prior)


def journaled_simulator(what: str, record: dict) -> envs.Simulator:
    """The simulator a journaled job or loop ran; one that cannot be made here (its module
    not on this PYTHONPATH, say) is a usage error naming it, not a damaged journal."""
    try:
        spec, config = record["env"], record.get("simulator_config")
    except (KeyError, TypeError) as exc:
        raise JournalError(f"{what}: its journaled record is unusable: {exc!r}") from None
    try:
        return envs.make(spec, config=config)  # this process allows any module
    except (ValueError, TypeError) as exc:
        raise UsageError(
            f"{what}: its simulator cannot be made here: {exc} (resume with the PYTHONPATH "
            "and packages it started with)"
        ) from None


def _resumed(args: argparse.Namespace, journal: Journal | None) -> JobToRun:
    if journal is None:
        raise UsageError("--resume needs the journal; drop --no-journal")
    jj = journal.load(args.resume)
    loop = jj.run.get("online_loop") if isinstance(jj.run, dict) else None
    if isinstance(loop, dict) and "loop" in loop:  # a round (or its generation) of a loop
        raise UsageError(
            f"job {args.resume} is part of round {jj.run.get('round')} of the online loop "
            f"{loop['loop']}: resume the loop, "
            f"{options.resume_command('online', loop['loop'], args)}"
        )
    if isinstance(jj.run, dict) and "smc_run" in jj.run:  # ABC-SMC generation g ≥ 1
        raise UsageError(
            f"job {args.resume} is generation {jj.run.get('smc_generation')} of the ABC-SMC "
            f"run {jj.run['smc_run']}: resume the run, "
            f"{options.resume_command(args.command, jj.run['smc_run'], args)}"
        )
    try:
        settings = SolveSettings.from_dict(jj.run["settings"])
    except (KeyError, ValueError, TypeError, AttributeError) as exc:
        raise JournalError(
            f"job {args.resume}: its journaled settings are unusable: {exc!r}"
        ) from None
    if conflict := resume_conflict(args, settings):
        raise UsageError(conflict)
    if jj.finished:
        return JobToRun(None, None, None, jj.run, jj, finished=jj.result)
    sim = journaled_simulator(f"job {args.resume}", jj.run)
    try:
        prior = prior_from_spec(jj.run["prior"]) if jj.run.get("prior") else None
        data_file = jj.run.get("data")
        if data_file:
            data_file = {"path": str(data_file["path"]), "sha256": str(data_file["sha256"])}
    except (KeyError, ValueError, TypeError, AttributeError) as exc:
        raise JournalError(f"job {args.resume}: its journaled run is unusable: {exc!r}") from None
    journal.lock(args.resume)  # one coordinator per job; JobLocked says who has it
    data, notes = None, []
    if data_file:
        try:
            data = load_data(data_file["path"], sim, settings, notes)
        except DataFileError as exc:
            raise UsageError(str(exc)) from None
        if file_sha256(data_file["path"]) != data_file["sha256"]:
            raise UsageError(
                f"job {args.resume}: the data file {data_file['path']!r} changed since the "
                "job started; it cannot be resumed"
            )
        say_notes(notes)
    return JobToRun(sim, settings, data, jj.run, jj, prior=prior)


def load_data(path: str, sim, settings: SolveSettings, notes: list[str]) -> Episodes:
    """The job's log, cut at its horizon as its simulated episodes are; its notes go into
    ``notes``, for :func:`say_notes` once the job is not refused (one line if it is)."""
    return load_history(path, sim, gamma=settings.gamma, horizon=settings.horizon, notes=notes)


def say_notes(notes: list[str]) -> None:
    for note in notes:
        print(f"note: {note}", file=sys.stderr, flush=True)


def file_sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
