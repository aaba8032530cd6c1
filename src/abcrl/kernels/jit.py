"""numba when it is installed, numpy when not: the one switch of the fast engine.

Every formula of the fast engine is written once, with operators that mean the
same on a float and on a numpy array (+ − × /, comparisons, np.floor, np.rint,
np.minimum, :func:`select`). numpy runs it on whole arrays; numba compiles it into
a loop over rows. Both round every operation the IEEE way and numba compiles
without fast-math (no fused multiply-add, no reassociation), so both give the same
bits: tests/test_fast_engine.py checks it row for row.

numba is imported, and the kernels compiled (about 20 s, then cached on disk), on
the first compiled call only: a process that never runs the fast engine does not
pay for it.

The disk cache is a folder named by a digest of every source file of this package
(:func:`cache_dir`): numba checks only the file of the function it compiled, so a
change to a formula inlined from another file (an upgrade, an edit) would otherwise
load the old machine code, and the kernels would no longer give numpy's numbers.
"""

from __future__ import annotations

import importlib.util
import os
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from abcrl.code_id import digest

_INLINE: list[Callable[..., Any]] = []
_LOCK = threading.Lock()
_READY = False


def compiled_available() -> bool:
    """Whether the compiled kernels can run: numba is installed and ABCRL_NO_NUMBA is
    unset (or "" or "0")."""
    off = os.environ.get("ABCRL_NO_NUMBA", "") not in ("", "0")
    return not off and importlib.util.find_spec("numba") is not None


def inline(fn: Callable[..., Any]) -> Callable[..., Any]:
    """A formula of floats or arrays: called from Python it is itself (numpy on arrays);
    called from a kernel, numba compiles it inline."""
    _INLINE.append(fn)
    return fn


def select(condition, a, b):
    """``a`` where ``condition``, else ``b``: np.where on arrays, a branch-free
    conditional inside a kernel."""
    return np.where(condition, a, b)


class Kernel:
    """A loop over rows, compiled by numba on its first call (cached on disk)."""

    def __init__(self, fn: Callable[..., Any]) -> None:
        self.fn, self._compiled = fn, None

    def __call__(self, *args: Any) -> Any:
        if self._compiled is None:
            with _LOCK:
                if self._compiled is None:
                    numba = _numba()
                    given = numba.config.CACHE_DIR  # numba places the cache when it wraps
                    numba.config.CACHE_DIR = cache_dir(given)
                    try:
                        self._compiled = numba.njit(error_model="numpy", cache=True, nogil=True)(
                            self.fn
                        )
                    finally:
                        numba.config.CACHE_DIR = given
        return self._compiled(*args)


def sources_digest(folder: Path = Path(__file__).parent) -> str:
    """A digest of the kernels' sources (every .py file of ``folder``)."""
    return digest({path.name: path for path in folder.glob("*.py")})


def cache_dir(given: str = "") -> str:
    """Where the compiled kernels are cached: ``kernels-DIGEST`` under NUMBA_CACHE_DIR
    (``given``) or else the user's cache folder ($XDG_CACHE_HOME or ~/.cache)/abcrl.
    Without either (no home), "": numba's own choice."""
    home = os.path.expanduser("~")
    user = os.environ.get("XDG_CACHE_HOME") or (
        os.path.join(home, ".cache") if os.path.isabs(home) else ""
    )
    base = given or (os.path.join(user, "abcrl") if user else "")
    return os.path.join(base, f"kernels-{sources_digest()}") if base else ""


def kernel(fn: Callable[..., Any]) -> Kernel:
    return Kernel(fn)


def _numba() -> Any:
    """numba, with the formulas registered for kernels to inline (once)."""
    global _READY
    import numba
    import numba.extending

    if not _READY:
        for fn in _INLINE:
            numba.extending.register_jitable(inline="always")(fn)

        @numba.extending.overload(select)
        def _select_scalar(condition, a, b):
            return lambda condition, a, b: a if condition else b

        _READY = True
    return numba
