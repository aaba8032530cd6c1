"""Building a gymnasium environment for θ: its own ``__init__`` with θ's attributes pinned.

An environment's constructor often derives constants from others (CartPole:
``total_mass = masspole + masscart``). Setting θ's attributes after
construction would leave those at the defaults, so the instance for a θ is
built by running the class's ``__init__`` on an instance whose assignments to
θ's names keep θ's values: all that ``__init__`` derives is derived from θ.

The pinned values may be numbers (one instance per θ, abcrl.envs.gym_adapter)
or arrays of one value per row (a vector environment stepping many θ at once,
abcrl.envs.gym_vector): the same construction serves both.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from abcrl.envs.arith import Formula


def pinned_class(cls: type) -> type:
    """``cls`` whose instances keep ``_abcrl_pins``' values whatever is assigned to them."""

    def __setattr__(self, name: str, value: Any) -> None:
        pins = self.__dict__.get("_abcrl_pins", {})
        cls.__setattr__(self, name, pins.get(name, value))

    return type(cls.__name__, (cls,), {"__setattr__": __setattr__, "__module__": cls.__module__})


def build(
    pinned: type,
    pins: Mapping[str, Any],
    kwargs: Mapping[str, Any],
    formulas: Mapping[str, tuple[str, Formula]],
    owner: str,
) -> Any:
    """An instance of ``pinned`` (from :func:`pinned_class`) for θ = ``pins``.

    ``formulas`` are the job file's derivations (target → (text, formula)), applied
    after ``__init__``; a value that is not finite is refused, naming the θ.
    """
    env = pinned.__new__(pinned)
    object.__setattr__(env, "_abcrl_pins", dict(pins))
    pinned.__init__(env, **kwargs)
    for name, value in pins.items():  # constants the constructor never assigns
        setattr(env, name, value)  # (class attributes, e.g. Acrobot's LINK_MASS_1)
    for target, (text, formula) in formulas.items():
        with np.errstate(all="ignore"):
            try:
                value = np.asarray(formula(pins), dtype=np.float64)
            except (ArithmeticError, ValueError, TypeError):
                value = np.asarray(np.nan)
        bad = np.flatnonzero(~np.isfinite(value.ravel()))
        if bad.size:
            i = int(bad[0])
            at = {k: float(np.ravel(v)[i] if np.ndim(v) else v) for k, v in pins.items()}
            raise ValueError(
                f"{owner}: derive {target} = {text!r} is not a finite number at θ = {at}"
            )
        setattr(env, target, float(value) if value.ndim == 0 else value)
    return env
