"""Parametrised simulators: the built-ins, a registry, and users' classes by import path.

A simulator is named in one of three ways:

- a registered name: ``mountain-car``, ``pendulum`` (and anything ``register``-ed);
- an import path ``package.module:Class``;
- the name of an entry point in the group ``abcrl.simulators`` (a package's
  ``[project.entry-points."abcrl.simulators"]`` table), which points to such a path.

Workers run what a job names, so :func:`make` takes an allow-list: a module
that is not on it is refused *before* it is imported. The command line of
your own process allows what you name; workers allow the built-ins only,
plus what their ``--allow`` options add.
"""

from __future__ import annotations

import re

from abcrl.allow import ANY, BUILT_INS, Allow, NotAllowed, load_class
from abcrl.envs.base import Simulator
from abcrl.envs.mountain_car import MountainCar
from abcrl.envs.pendulum import Pendulum

ENTRY_POINT_GROUP = "abcrl.simulators"
_REGISTRY: dict[str, type[Simulator]] = {}
_PATH = re.compile(r"(?P<module>[A-Za-z_]\w*(\.[A-Za-z_]\w*)*):(?P<cls>[A-Za-z_]\w*)")


class SimulatorNotAllowed(NotAllowed):
    """A job named a simulator module that this process does not allow."""


def register(cls: type[Simulator]) -> type[Simulator]:
    """Make a simulator class available by its ``name`` (usable as a decorator)."""
    if cls.name in _REGISTRY and _REGISTRY[cls.name] is not cls:
        raise ValueError(f"a simulator named {cls.name!r} is already registered")
    _REGISTRY[cls.name] = cls
    return cls


def names() -> list[str]:
    """The registered names (built-ins and ``register``-ed classes)."""
    return sorted(_REGISTRY)


def entry_points() -> dict[str, str]:
    """Installed simulators: entry-point name → ``module:Class`` (nothing is imported)."""
    from importlib.metadata import entry_points

    return {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}


GYM_PREFIX = "gymnasium:"
#: A gymnasium id abcrl makes: [namespace/]name[-vN]. gymnasium would import MODULE for
#: "MODULE:name" before making it; that import is the allow-list's to grant, not the id's.
_GYM_ID = re.compile(r"(?:[A-Za-z0-9_-]+/)?[A-Za-z0-9_.-]+")


def resolve(name: str) -> str | None:
    """The ``module:Class`` path a name stands for; None for a registered name or a gymnasium id."""
    if name in _REGISTRY or (name.startswith(GYM_PREFIX) and len(name) > len(GYM_PREFIX)):
        return None
    if _PATH.fullmatch(name):
        return name
    path = entry_points().get(name)
    if path is not None and _PATH.fullmatch(path):
        return path
    raise ValueError(
        f"unknown simulator {name!r}; registered: {', '.join(names())}; "
        "or give package.module:Class, or an entry point of group abcrl.simulators"
    )


def make(name: str, allow: Allow = ANY, config: dict | None = None) -> Simulator:
    """Instantiate a simulator by name; a module ``allow`` does not permit is never imported.

    ``config`` configures a ``gymnasium:ID`` simulator (abcrl.envs.gym_adapter).
    """
    path = resolve(name)
    if path is None and name.startswith(GYM_PREFIX):
        if not _GYM_ID.fullmatch(name[len(GYM_PREFIX) :]):
            raise ValueError(
                f"simulator {name!r}: a gymnasium id is [namespace/]name[-vN], without ':' "
                "(gymnasium would import the module named before it); name the module that "
                'registers your environment in the job file: [gymnasium] module = "…"'
            )
        if not allow.permits("gymnasium"):
            raise SimulatorNotAllowed(
                f"simulator {name!r} (module gymnasium) is not allowed here "
                f"(allowed: {allow.describe()}); start the worker with --allow gymnasium"
            )
        if not config or "params" not in config:
            raise ValueError(
                f"{name}: a gymnasium simulator needs its θ attributes: a job file with "
                '[gymnasium] params = ["gravity", …] (docs/gymnasium.md)'
            )
        module = config.get("module")
        if module is not None and not allow.permits(module):  # before it is imported
            raise SimulatorNotAllowed(
                f"simulator {name!r} (its environment registered by module {module}) is not "
                f"allowed here (allowed: {allow.describe()}); start the worker with "
                f"--allow {module}"
            )
        from abcrl.envs.gym_adapter import GymSimulator

        return GymSimulator(name[len(GYM_PREFIX) :], **config)
    if path is None:
        return _REGISTRY[name]()
    if not allow.permits(path.split(":")[0]):  # said with the name given (an entry point)
        module = path.split(":")[0]
        raise SimulatorNotAllowed(
            f"simulator {name!r} (module {module}) is not allowed here "
            f"(allowed: {allow.describe()}); start the worker with --allow {module}"
        )
    cls = load_class(path, allow, Simulator, "simulator", SimulatorNotAllowed)
    try:
        return cls()
    except Exception as exc:  # a user's class that cannot be made (abstract, or it raises)
        raise ValueError(
            f"simulator {name!r}: {path}() raised {type(exc).__name__}: {exc}"
        ) from None


def config_of(sim: Simulator) -> dict | None:
    """The ``config`` that, with :func:`spec_of`, makes ``sim`` again (gymnasium only)."""
    return sim.config() if hasattr(sim, "config") and sim.name.startswith(GYM_PREFIX) else None


def modules_needed(sim: Simulator, data=None) -> list[str]:
    """What workers must allow to run a job of ``sim`` on ``data``: a user's simulator's
    module (or gymnasium), and the modules of users' policies in the log."""
    if (config := config_of(sim)) is not None:
        modules = ["gymnasium", *([config["module"]] if config.get("module") else [])]
    else:
        path = resolve(spec_of(sim))
        modules = [path.split(":")[0]] if path else []
    for policy in getattr(data, "policies", ()):
        d = policy.to_dict()
        while d.get("kind") == "epsilon-greedy":
            d = d["base"]
        if ":" in d.get("kind", "") and d["kind"].split(":")[0] not in modules:
            modules.append(d["kind"].split(":")[0])
    return modules


def spec_of(sim: Simulator) -> str:
    """The name that makes ``sim`` again in another process."""
    if sim.name.startswith(GYM_PREFIX):
        return sim.name
    cls = type(sim)
    if _REGISTRY.get(getattr(cls, "name", None)) is cls:
        return cls.name
    return f"{cls.__module__}:{cls.__qualname__}"


register(MountainCar)
register(Pendulum)

__all__ = [
    "ANY",
    "BUILT_INS",
    "Allow",
    "MountainCar",
    "Pendulum",
    "Simulator",
    "SimulatorNotAllowed",
    "config_of",
    "make",
    "modules_needed",
    "names",
    "register",
    "resolve",
    "spec_of",
]
