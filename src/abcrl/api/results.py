"""A finished job as a Python object: what an ``--out`` folder holds, as arrays.

:class:`Result` is built by :func:`abcrl.solve` (or a cluster's ``run``) and by
:func:`load` from an ``--out DIR``; ``result.save(DIR)`` writes that folder, so
``load(DIR)`` gives the same object back.
"""

from __future__ import annotations

import copy
import shutil
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from abcrl.diagnostics import weighted_moments
from abcrl.experiments import report
from abcrl.files.outdir import (
    FinishedRun,
    OutDirError,
    check_out,
    contents,
    policy_arrays,
    policy_from_npz,
    write_folder,
    write_out,
)
from abcrl.net.jobspec import job_to_wire
from abcrl.net.messages import encode
from abcrl.policies import Policy


def _weights(result: dict) -> np.ndarray | None:
    w = result.get("posterior", {}).get("weight")
    return None if w is None else np.asarray(w, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class Posterior:
    """The accepted θ (``--accept K``): ``theta`` (K, P) with its parameter ``names``;
    ABC-SMC's sample has ``weight`` (K,), and mean and sd are then weighted."""

    theta: np.ndarray
    names: tuple[str, ...]
    distance: np.ndarray
    weight: np.ndarray | None = None

    def _moments(self) -> tuple[np.ndarray, np.ndarray]:
        return weighted_moments(self.theta, self.weight)

    def __len__(self) -> int:
        return self.theta.shape[0]

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        return self.theta if dtype is None else self.theta.astype(dtype)

    def mean(self) -> dict[str, float]:
        return dict(zip(self.names, self._moments()[0].tolist(), strict=True))

    def sd(self) -> dict[str, float]:
        return dict(zip(self.names, self._moments()[1].tolist(), strict=True))

    def __repr__(self) -> str:
        mean, sd = self._moments()
        shown = ", ".join(
            f"{n}={m:.4g}±{s:.2g}" for n, m, s in zip(self.names, mean, sd, strict=True)
        )
        return f"Posterior({len(self)} θ: {shown})"


class Result:
    """A finished job. ``posterior``, ``policy``, ``values``, ``diagnostics``, ``theta``
    (the accepted θ by name), ``epsilon``; ``to_dict()`` is the ``--json`` result."""

    def __init__(
        self,
        result: dict,
        run: dict,
        posterior: dict[str, np.ndarray],
        tickets: dict[str, np.ndarray] | None,
        policy: Policy,
        *,
        finished: FinishedRun | None = None,
        source: Path | None = None,
    ) -> None:
        self._result, self._run, self._tickets = result, run, tickets
        self._post, self._finished, self._source = posterior, finished, source
        self.policy = policy
        self.posterior = Posterior(
            np.asarray(posterior["theta"], dtype=np.float64),
            tuple(run["param_names"]),
            np.asarray(posterior["distance"], dtype=np.float64),
            _weights(result),
        )

    @classmethod
    def of(cls, finished: FinishedRun) -> Result:
        run, tickets, post = contents(finished)
        return cls(finished.result, run, post, tickets, finished.planned.policy, finished=finished)

    @property
    def env(self) -> str:
        return self._result["env"]

    @property
    def values(self) -> dict[str, float]:
        return dict(self._result["values"])

    @property
    def diagnostics(self) -> dict[str, Any]:
        return self._result.get("diagnostics", {})

    @property
    def theta(self) -> dict[str, float]:
        return dict(self._result["accepted"]["params"])

    @property
    def epsilon(self) -> float:
        return float(self._result["epsilon"])

    def to_dict(self) -> dict[str, Any]:
        """The JSON result, as ``--json`` prints it and result.json holds it (a copy)."""
        return copy.deepcopy(self._result)

    def __repr__(self) -> str:
        values = ", ".join(f"{k}={v:.4g}" for k, v in self.values.items())
        warn = " (diagnostics warn)" if self.diagnostics.get("warnings") else ""
        seed = self._result["seed"]
        return f"<Result {self.env} seed={seed}: {self.posterior!r}; {values}{warn}>"

    def __eq__(self, other: object) -> bool:
        """The same answer: model, posterior, policy, values and diagnostics of the same
        job and seed; not the seconds it took, the tickets simulated on the way, nor which
        workers computed it (so a cluster's result equals solve's, as it is meant to)."""
        if not isinstance(other, Result):
            return NotImplemented
        return (
            _answer(self._result) == _answer(other._result)
            and self._run == other._run
            and _same_arrays(self._post, other._post)
            and self.policy.to_dict() == other.policy.to_dict()
        )

    __hash__ = None  # type: ignore[assignment]

    def save(self, out: str | Path, *, force: bool = False) -> Path:
        """Write the ``--out`` folder (report, load and the CLI read it); ``force`` replaces
        an earlier run's folder. OutDirError (a ValueError) if it cannot."""
        _check_path("save", out)
        if not isinstance(force, bool):
            raise TypeError(f"force must be True or False, got {force!r}")
        try:
            check_out(out, force=force)
            if self._finished is not None:
                write_out(out, self._finished, _encode_spec)
            elif self._source is not None:
                source = self._source
                write_folder(out, lambda tmp: _copy(source, tmp))
            else:
                raise OutDirError("this result has nothing to write")
        except OutDirError as exc:  # the folder rules are --out's: said in Python's words
            text = str(exc).removeprefix("--out ").replace("give --force", "give force=True")
            text = text.replace("an earlier --out", "an earlier save or --out")
            text = text.replace("cannot write --out ", "cannot save to ")
            raise OutDirError(text) from None
        return Path(out)

    def figures(self, map_axes: tuple[str, str] | None = None) -> dict[str, Any]:
        """``abcrl report``'s figures as matplotlib figures, by name (needs matplotlib)."""
        loaded = (self._result, self._run, self._post, self._tickets, policy_arrays(self.policy))
        return report.figures(loaded, map_axes)


class DiagnosticsWarning(UserWarning):
    """A result's diagnostics found that the inference learnt little (result.diagnostics)."""


def warn(result: Result) -> Result:
    """Each of the diagnostics' warnings as a Python warning, as the CLI prints them."""
    for text in result.diagnostics.get("warnings", []):
        warnings.warn(text, DiagnosticsWarning, stacklevel=3)
    return result


def load(out: str | Path) -> Result:
    """The :class:`Result` an ``--out`` folder holds (``abcrl solve/run --out DIR``)."""
    _check_path("load", out)
    out = Path(out)
    if not out.is_dir():
        raise report.ReportError(
            f"{out}: not a folder; give one that result.save(DIR) or --out DIR wrote"
        )
    try:
        result, run, post, tickets, policy = report._load(out)
    except report.ReportError as exc:
        raise report.ReportError(str(exc).replace("write one with --out", "not a folder that "
                                                  "result.save(DIR) or --out DIR wrote")) from None
    except EOFError:
        raise report.ReportError(f"{out}: unreadable (an empty .npz file)") from None
    needed = {"env", "seed", "values", "accepted", "epsilon"}
    try:
        if not (isinstance(result, dict) and needed <= result.keys() and isinstance(run, dict)):
            raise ValueError("result.json or run.json is not a result's")
        return Result(result, run, post, tickets, policy_from_npz(policy), source=out)
    except (KeyError, TypeError, ValueError, IndexError) as exc:  # a hand-edited folder
        raise report.ReportError(
            f"{out}: unreadable: its files do not hold a result ({type(exc).__name__}: {exc})"
        ) from None


def _encode_spec(job_id: str, job) -> bytes:
    return encode("job_spec", job_to_wire(job_id, job))


def _copy(source: Path, tmp: Path) -> None:
    for path in source.iterdir():
        if path.is_file():
            shutil.copy2(path, tmp / path.name)


def _check_path(what: str, out: object) -> None:
    if not isinstance(out, str | Path) or not str(out).strip():
        raise TypeError(f"{what} takes a folder's path (a str or Path), got {out!r}")


#: A result's fields that say how it was computed, not what it is (Result.__eq__).
_BOOKKEEPING = (
    "seconds", "job", "workers", "dropped", "refused", "journal", "cluster", "tickets_simulated",
)  # fmt: skip


def _answer(result: dict) -> dict:
    return {k: v for k, v in result.items() if k not in _BOOKKEEPING}


def _same_arrays(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
