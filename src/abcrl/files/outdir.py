"""``--out DIR``: a job's results on disk, for ``abcrl report DIR`` and for you.

DIR/result.json   the JSON result (as ``--json`` prints it)
DIR/run.json      the simulator, its parameters, θ* and the prior (plain data)
DIR/tickets.npz   every simulated ticket of the rounds ABC tried: ticket, theta,
                  utility, distance, complete (False: stopped early, distance
                  a lower bound), epsilon (its round's threshold). A cluster's
                  samplers may have run into the next round before the
                  decision reached them; those tickets count in
                  tickets_simulated but are not kept here.
DIR/posterior.npz the accepted tickets kept (``--accept K``), same arrays
DIR/policy.npz    the returned policy: basis low/high/k and weights
DIR/journal.sqlite the job spec and every ticket result (abcrl.files.journal), as a
                  coordinator's journal holds them

The folder is written whole or not at all: every file goes into a sibling
temporary folder, which then takes DIR's place in one rename (an atomic
exchange with the previous run's folder, where the kernel has one), so a
crash or a full disk at any moment leaves DIR holding the previous run or the
new one, never a mix. Nothing is pickled.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import os
import shutil
import sqlite3
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from abcrl.basis import RBFBasis
from abcrl.envs import Simulator, spec_of
from abcrl.files import atomic
from abcrl.files.journal import Journal, JournalError
from abcrl.planning import Planned
from abcrl.policies import (
    ForestGreedyPolicy,
    GridGreedyPolicy,
    PlannedPolicy,
    Policy,
    linear_greedy,
    policy_from_dict,
)
from abcrl.priors import Prior
from abcrl.rejection import AbcResult, round_epsilon
from abcrl.sequential import SolveSettings, logged_from_record, ticket_job
from abcrl.statistics import FeatureSummary
from abcrl.tickets import TicketJob, TicketResults

#: (job id, job) → the job spec's bytes, as the journal keeps them.
SpecEncoder = Callable[[str, TicketJob], bytes]


def _save_npz(path: Path, **arrays: np.ndarray) -> None:
    with atomic.atomic_path(path) as tmp, tmp.open("wb") as f:
        np.savez(f, **arrays)


def _tickets(res: TicketResults, epsilon0: float, n_sam: int, nearest: float | None = None
             ) -> dict[str, np.ndarray]:  # fmt: skip
    """The columns of tickets.npz and posterior.npz; ``epsilon`` is the ε each ticket was
    judged at: its round's, or under the nearest rule (``nearest``) the one ε it set."""
    eps = round_epsilon(epsilon0, res.ticket // n_sam) if nearest is None else (
        np.full(res.ticket.shape, nearest))  # fmt: skip
    return {
        "ticket": res.ticket,
        "theta": res.theta,
        "utility": res.utility,
        "distance": res.distance,
        "complete": res.complete,
        "epsilon": eps,
    }


#: What a folder written by --out (and then drawn by abcrl report) may hold: only such
#: a folder, or an empty one, is replaced by the next run.
OUR_FILES = frozenset(
    {"result.json", "run.json", "tickets.npz", "posterior.npz", "policy.npz", "journal.sqlite"}
    | {"journal.sqlite-wal", "journal.sqlite-shm"}
    | {f"{n}.png" for n in ("posterior-marginals", "posterior-pairs", "rounds", "distances")}
    | {"policy.png"}
    | {"online.json", "history.npz", "online.png"}  # abcrl online's
)


class OutDirError(ValueError):
    """``--out DIR`` cannot be (or was not) written; the message is one line."""


def check_out(out: str | Path, *, force: bool = True) -> None:
    """Refuse, before any work, a DIR the run could not replace without losing someone's
    files; without ``force`` (``--force``), also a DIR that holds an earlier run."""
    out = Path(out)
    if out.is_symlink() and not out.is_dir():
        raise OutDirError(f"--out {out}: a dangling symbolic link; give a folder")
    if not out.exists():
        return
    if not out.is_dir():
        raise OutDirError(f"--out {out}: not a folder")
    names = sorted(p.name for p in out.iterdir() if not _atomic_leftover(p.name))
    foreign = [n for n in names if n not in OUR_FILES]
    if names and not foreign and not force:
        shown = ", ".join(names[:3]) + (", …" if len(names) > 3 else "")
        raise OutDirError(
            f"--out {out}: holds an earlier run ({shown}); give --force to replace it, "
            "or a new folder"
        )
    if foreign:
        shown = ", ".join(foreign[:3]) + (", …" if len(foreign) > 3 else "")
        raise OutDirError(
            f"--out {out}: holds files an earlier --out did not write ({shown}); the run "
            "replaces the whole folder: give a new or empty one"
        )


def _atomic_leftover(name: str) -> bool:
    """A temporary file of abcrl.files.atomic a crash left behind (.NAME.PID.tmpSUFFIX)."""
    for ours in OUR_FILES:
        if name.startswith(f".{ours}."):
            pid, _, rest = name[len(ours) + 2 :].partition(".")
            if pid.isdigit() and rest.startswith("tmp"):
                return True
    return False


@dataclass
class FinishedRun:
    """What a finished solve or run leaves for its folder: the result, ABC's and LSPI's."""

    result: dict
    abc: AbcResult
    planned: Planned
    sim: Simulator
    prior: Prior


def write_out(out: str | Path, run: FinishedRun, encode_spec: SpecEncoder) -> None:
    """Write the run's folder at ``out`` whole, replacing an earlier run's; OutDirError if not.

    ``encode_spec(job_id, job)`` gives the job spec the folder's journal keeps
    (the wire's encoding, abcrl.net, which this layer does not import). On
    failure ``out`` is as it was (the previous run's folder, or none) and no
    temporary folder is left behind.
    """
    write_folder(out, lambda tmp: _write_files(tmp, run, encode_spec))


def write_folder(out: str | Path, fill: Callable[[Path], None]) -> None:
    """Make ``out`` the folder ``fill(tmp)`` writes, whole or not at all (OutDirError)."""
    out = Path(os.path.realpath(out))  # a symbolic link to a folder: replace the folder
    check_out(out)
    _remove_leftovers(out)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    try:
        shutil.rmtree(tmp, ignore_errors=True)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp.mkdir()
        fill(tmp)
        _fsync(tmp)
        _put_in_place(tmp, out)
    except (OSError, sqlite3.Error, JournalError) as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        kept = "the previous run's folder is kept" if out.is_dir() else "nothing was written"
        raise OutDirError(f"cannot write --out {out}: {_reason(exc)}; {kept}") from None


def _reason(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    return str(exc)


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [
        ctypes.c_int,
        ctypes.c_char_p,
        ctypes.c_int,
        ctypes.c_char_p,
        ctypes.c_uint,
    ]
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        return False  # this kernel or file system cannot exchange
    raise OSError(err, os.strerror(err), str(b))


def _put_in_place(tmp: Path, out: Path) -> None:
    """Make the complete folder ``tmp`` be ``out``; the previous ``out``, if any, is deleted."""
    if not out.exists():
        os.rename(tmp, out)
    elif _exchange(tmp, out):
        shutil.rmtree(tmp, ignore_errors=True)  # tmp now holds the previous run
    else:  # two renames: a crash between them leaves the previous run at .NAME.old-PID
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        os.rename(out, old)
        os.rename(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    _fsync(out.parent)


def _remove_leftovers(out: Path) -> None:
    """Temporary folders of earlier writers of ``out`` whose process is gone."""
    with contextlib.suppress(OSError):
        for p in out.parent.glob(f".{out.name}.*-*"):
            kind, _, pid = p.name[len(out.name) + 2 :].partition("-")
            if kind in ("tmp", "old") and pid.isdigit() and not _alive(int(pid)):
                shutil.rmtree(p, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _write_files(out: Path, finished: FinishedRun, encode_spec: SpecEncoder) -> None:
    run, tickets, posterior = contents(finished)
    atomic.write_text(out / "run.json", json.dumps(run, indent=1))
    if tickets is not None:
        _save_npz(out / "tickets.npz", **tickets)
    _save_npz(out / "posterior.npz", **posterior)
    save_policy(out / "policy.npz", finished.planned.policy)
    _journal(out / "journal.sqlite", finished, encode_spec)
    atomic.write_text(out / "result.json", json.dumps(finished.result, indent=1))


def contents(finished: FinishedRun) -> tuple[dict, dict | None, dict]:
    """run.json's record, tickets.npz's arrays (None without tickets) and posterior.npz's:
    what the folder holds besides result.json and the policy, as written."""
    result, abc, sim = finished.result, finished.abc, finished.sim
    s = result["settings"]["abc"]
    e0, n_sam = s["epsilon"], s["n_sam"]
    nearest = abc.epsilon if s.get("nearest") else None
    run = {
        "simulator": spec_of(sim),
        "name": sim.name,
        "param_names": list(sim.param_names),
        "theta_star": list(sim.theta_star),
        "state_names": list(sim.state_names),
        "n_actions": sim.n_actions,
        "prior": finished.prior.to_spec(),
        "n_sam": n_sam,
        "epsilon0": e0,
    }
    tickets = None
    if "smc" in result:  # ABC-SMC: its last generation, judged at that generation's ε
        last = result["smc"]["generations"][-1]
        nearest, kept = last["epsilon"], last["needed"]  # its tickets to its N-th acceptance
    else:
        kept = abc.rounds * n_sam
    if abc.tickets is not None:
        tickets = _tickets(abc.tickets.take(abc.tickets.ticket < kept), e0, n_sam, nearest)
    posterior = _tickets(abc.posterior, e0, n_sam, nearest)
    if "weight" in result.get("posterior", {}):  # ABC-SMC's importance weights
        posterior["weight"] = np.asarray(result["posterior"]["weight"], dtype=np.float64)
    return run, tickets, posterior


def save_policy(path: Path, policy: Policy) -> None:
    """policy.npz: a linear-greedy policy's basis low/high/k and weights, a grid-greedy
    one's grid low/high/cells and q table, or a forest-greedy one's n_actions, inputs,
    roots and nodes."""
    _save_npz(path, **policy_arrays(policy))


def policy_arrays(policy: Policy) -> dict[str, np.ndarray]:
    """policy.npz's arrays: low, high and k, weights (linear-greedy), cells, q (grid), or
    n_actions, inputs, roots, nodes (forest)."""
    if isinstance(policy, ForestGreedyPolicy):
        f = policy.forest
        return {"n_actions": np.array(policy.n_actions), "inputs": np.array(f.inputs),
                "roots": f.roots, "nodes": f.nodes}  # fmt: skip
    if isinstance(policy, GridGreedyPolicy):
        g = policy.grid
        return {"low": g.low, "high": g.high, "cells": np.array(g.cells), "q": policy.q}
    d = policy.to_dict()
    basis = d["basis"]
    return {
        "low": np.asarray(basis["low"]),
        "high": np.asarray(basis["high"]),
        "k": np.array(basis["k"]),
        "weights": np.asarray(d["weights"]),
    }


def npz_fields(files) -> tuple[str, ...]:
    """The arrays a policy.npz holding ``files`` must have, by the kind they say it is."""
    if "nodes" in files:
        return ("n_actions", "inputs", "roots", "nodes")
    if "q" in files:
        return ("low", "high", "cells", "q")
    return ("low", "high", "k", "weights")


def policy_from_npz(arrays) -> PlannedPolicy:
    """policy.npz's arrays back to the policy (ValueError, whatever is wrong with them)."""
    try:
        if "nodes" in arrays:
            forest = {"inputs": _count(arrays, "inputs"), "roots": arrays["roots"],
                      "nodes": arrays["nodes"]}  # fmt: skip
            n_actions = _count(arrays, "n_actions")
            return policy_from_dict(
                {"kind": "forest-greedy", "n_actions": n_actions, "forest": forest}
            )
        if "q" in arrays:
            cells = _count(arrays, "cells")
            grid = {"low": arrays["low"], "high": arrays["high"], "cells": cells}
            return policy_from_dict({"kind": "grid-greedy", "grid": grid, "q": arrays["q"]})
        k = _count(arrays, "k")
        basis = {"kind": "rbf", "low": arrays["low"], "high": arrays["high"], "k": k}
        return linear_greedy(basis, arrays["weights"])
    except (KeyError, TypeError, ValueError, OverflowError, IndexError) as exc:
        why = f"{type(exc).__name__}: {exc}"
        raise ValueError(f"policy.npz does not hold a policy ({why})") from None


def _count(arrays, name: str) -> int:
    """A count stored as one integer (int(3.7) would quietly make it 3)."""
    value = np.asarray(arrays[name])
    if value.shape != () or value.dtype.kind not in "iu":
        raise ValueError(f"{name} must be one integer, got {value.dtype} of shape {value.shape}")
    return int(value)


def _journal(path: Path, finished: FinishedRun, encode_spec: SpecEncoder) -> None:
    """The job as a journal: its spec (rebuilt from the result's settings) and its tickets."""
    result, abc, sim, prior = finished.result, finished.abc, finished.sim, finished.prior
    settings = SolveSettings.from_dict(result["settings"])
    job_id = result.get("job") or "job-local"
    features = None
    if "statistic_features" in result:  # rebuilt from the result, not from a second pilot
        sf = result["statistic_features"]
        features = FeatureSummary(
            RBFBasis.from_dict(sf["basis"]), sf["data"], sf["weights"], sf.get("ends", False),
            sf.get("shares"), sf.get("log_weights"), sf.get("stride", 1),
        )  # fmt: skip
    job = ticket_job(sim, logged_from_record(result["logged"]), settings, prior,
                     features=features, horizon=result.get("abc_horizon"))  # fmt: skip
    spec = encode_spec(job_id, job)
    path.unlink(missing_ok=True)
    with Journal(path, pause_on_error=False) as journal:  # a copy: whole, or the folder fails
        journal.start(job_id, spec, {"env": spec_of(sim), "settings": settings.to_dict()},
                      sim.n_params)  # fmt: skip
        if abc.tickets is not None:
            journal.add(job_id, abc.tickets)
        journal.finish(job_id, result)
