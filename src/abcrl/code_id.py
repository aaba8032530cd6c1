"""Which code computes the numbers: a digest of abcrl's sources and of the versions of
Python and the numeric libraries it uses.

A ticket's result and a plan are pure functions of the job and of the code that
computes them. Two workers running different code (a host upgraded before the
others, an edited checkout, another numpy, whose ufuncs may round differently)
give other numbers for the same ticket, and a cluster that took results from both
would mix two versions' answers without a sign. So job specs and plan requests
carry the coordinator's code id: a sampler or planner with another one refuses the
job and says both, and a journal written by other code is not resumed (its job
spec differs from the one rebuilt).
"""

from __future__ import annotations

import hashlib
import importlib.util
import sys
from collections.abc import Mapping
from functools import cache
from importlib import metadata
from pathlib import Path

#: Hex digits of the digest that travel.
LENGTH = 16


@cache
def code_id() -> str:
    """This process's code id, computed once (at ``import abcrl``: the sources as the
    process found them then; a worker started before an upgrade keeps its old id)."""
    return digest(_sources(), head=_numerics())


def digest(files: Mapping[str, Path], head: str = "") -> str:
    """LENGTH hex digits of sha256 over ``head`` and each file's name and bytes, in name
    order (also the name of the fast engine's kernel cache, abcrl.kernels.jit)."""
    h = hashlib.sha256(head.encode())
    for name, path in sorted(files.items()):
        h.update(name.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:LENGTH]


#: The libraries whose versions can change abcrl's numbers on any worker: numpy's
#: ufuncs, scipy's prior distributions. Not numba: its kernels give numpy's bits
#: (tests/test_fast_engine.py), so a worker without it takes part. Not scikit-learn,
#: which only FQI planners use: give their hosts the same version.
NUMERIC_LIBRARIES = ("numpy", "scipy")


def _numerics() -> str:
    """Python's minor version and the numeric libraries' versions ("-": not installed)."""
    versions = [f"python {sys.version_info.major}.{sys.version_info.minor}"]
    for lib in NUMERIC_LIBRARIES:
        try:
            versions.append(f"{lib} {metadata.version(lib)}")
        except metadata.PackageNotFoundError:
            versions.append(f"{lib} -")
    return "\0".join(versions) + "\0"


def _sources() -> dict[str, Path]:
    """abcrl's source files by module path (``abcrl/…``, ``abcrl/services/…``), the same
    for an editable checkout (services/ beside src/abcrl) and an installed wheel
    (abcrl/services inside abcrl); found without importing the services."""
    roots = [("abcrl", Path(__file__).resolve().parent)]
    spec = importlib.util.find_spec("abcrl.services")
    if spec is not None and spec.submodule_search_locations:
        roots += [("abcrl/services", Path(p).resolve()) for p in spec.submodule_search_locations]
    found: dict[str, Path] = {}
    for prefix, root in roots:
        for path in root.rglob("*.py"):
            if "__pycache__" not in path.parts:
                found[f"{prefix}/{path.relative_to(root).as_posix()}"] = path
    return found


def mismatch(theirs: str, role: str) -> str | None:
    """Why this ``role`` refuses work specified by code ``theirs`` (None: the same)."""
    ours = code_id()
    if theirs == ours:
        return None
    return (
        f"the coordinator runs abcrl code {theirs}, this {role} {ours} (another abcrl or "
        "numpy version, or edited sources): its numbers would differ; run the same abcrl "
        "on every host"
    )
