"""Which user modules a process may import (simulators, policies), and loading a class from one.

A job names user code by import path, ``package.module:Class``; a worker
imports it only if its ``--allow`` list permits the module, and refuses
*before* importing otherwise. Nothing from the network is ever unpickled or
executed: what travels is the path and plain-data parameters.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

#: A module's dotted name, as a job may give it (``myenvs``, ``lab.envs``).
MODULE = r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*"


class NotAllowed(ValueError):
    """A job named a module that this process does not allow."""


@dataclass(frozen=True)
class Allow:
    """Which modules may be imported: ``modules`` and their submodules."""

    modules: tuple[str, ...] = ()
    everything: bool = False

    def permits(self, module: str) -> bool:
        return self.everything or any(
            module == m or module.startswith(m + ".") for m in self.modules
        )

    def describe(self) -> str:
        if self.everything:
            return "any module"
        return "built-ins" + "".join(f", {m}" for m in self.modules)


#: What a local command line allows: the user names the module themselves.
ANY = Allow(everything=True)
#: What a worker allows unless told otherwise.
BUILT_INS = Allow()


def load_class(path: str, allow: Allow, base: type, what: str, refused: type = NotAllowed):
    """The class at ``package.module:Class``, a subclass of ``base``; ``refused`` (a
    NotAllowed) before any import when ``allow`` does not permit the module."""
    module, _, name = path.partition(":")
    if not module or not name:
        raise ValueError(f"{what} {path!r} must be package.module:Class")
    if not allow.permits(module):
        raise refused(
            f"{what} {path!r} (module {module}) is not allowed here "
            f"(allowed: {allow.describe()}); start the worker with --allow {module}"
        )
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"cannot load {what} {path!r}: {exc}") from None
    except Exception as exc:  # the module's own code failed as it was imported
        raise ValueError(
            f"cannot load {what} {path!r}: importing {module} raised {type(exc).__name__}: {exc}"
        ) from None
    if not (isinstance(cls, type) and issubclass(cls, base)):
        raise ValueError(f"{path} is not a subclass of {base.__module__}.{base.__name__}")
    return cls
