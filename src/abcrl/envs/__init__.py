"""Parametrised simulators and the registry that names them."""

from __future__ import annotations

from abcrl.envs.base import Simulator
from abcrl.envs.mountain_car import MountainCar
from abcrl.envs.pendulum import Pendulum

_REGISTRY: dict[str, type[Simulator]] = {}


def register(cls: type[Simulator]) -> type[Simulator]:
    """Make a simulator class available by its ``name`` (usable as a decorator)."""
    if cls.name in _REGISTRY and _REGISTRY[cls.name] is not cls:
        raise ValueError(f"a simulator named {cls.name!r} is already registered")
    _REGISTRY[cls.name] = cls
    return cls


def names() -> list[str]:
    return sorted(_REGISTRY)


def make(name: str) -> Simulator:
    """Instantiate a registered simulator by name."""
    try:
        return _REGISTRY[name]()
    except KeyError:
        raise ValueError(f"unknown simulator {name!r}; registered: {', '.join(names())}") from None


register(MountainCar)
register(Pendulum)

__all__ = ["MountainCar", "Pendulum", "Simulator", "make", "names", "register"]
