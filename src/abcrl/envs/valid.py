"""θ's valid set: the conditions a simulator declares, e.g. ``valid = ("x_min < x_max",)``.

A model outside its simulator's valid set (an empty state box, a zero
time step) is no model at all: stepping it divides by zero, allocates without
bound or never ends. So the set is checked wherever θ enters: on a prior's
whole support before any work (a prior that *can* draw an invalid model is
refused, not discovered mid-job), on every sampled θ, on every plan request and
on every θ that arrives over the network.

A condition is ``NAME OP NAME`` or ``NAME OP NUMBER`` with OP one of
``< <= > >=``. Every θ must also be finite, whatever the simulator declares.
"""

from __future__ import annotations

import functools
import operator
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

_CONDITION = re.compile(r"^\s*([A-Za-z_]\w*)\s*(<=|>=|<|>)\s*(\S+)\s*$")
_OPS = {"<": operator.lt, "<=": operator.le, ">": operator.gt, ">=": operator.ge}


class InvalidTheta(ValueError):
    """θ (or a prior's support) lies outside the simulator's valid set."""


@dataclass(frozen=True)
class Condition:
    """``θ[left] op θ[right]`` (``right`` an index) or ``θ[left] op right`` (a number)."""

    text: str
    left: int
    op: str
    right: int | float
    right_is_param: bool

    def holds(self, theta: np.ndarray) -> np.ndarray:
        """Per row of ``theta`` ``(n, P)``."""
        rhs = theta[:, self.right] if self.right_is_param else self.right
        return _OPS[self.op](theta[:, self.left], rhs)

    def holds_on_box(self, low: np.ndarray, high: np.ndarray) -> bool:
        """True when every θ in the box [low, high] satisfies the condition."""
        if self.op in ("<", "<="):  # the worst case is the left side high, the right low
            lhs = high[self.left]
            rhs = low[self.right] if self.right_is_param else self.right
        else:
            lhs = low[self.left]
            rhs = high[self.right] if self.right_is_param else self.right
        return bool(_OPS[self.op](lhs, rhs))


@functools.lru_cache(maxsize=256)
def parse(
    valid: tuple[str, ...], param_names: tuple[str, ...], owner: str
) -> tuple[Condition, ...]:
    """The declared conditions; a malformed one is a ValueError naming the simulator.

    Cached: θ is checked on every lease and every result message.
    """
    index = {name: i for i, name in enumerate(param_names)}
    out = []
    for text in valid:
        m = _CONDITION.match(str(text))
        if m is None or m.group(1) not in index:
            raise ValueError(
                f"{owner}: valid condition {text!r} must read 'PARAM OP PARAM' or "
                f"'PARAM OP NUMBER' with OP one of < <= > >= and PARAM one of "
                f"{', '.join(param_names)}"
            )
        left, op, right = m.groups()
        if right in index:
            out.append(Condition(text, index[left], op, index[right], True))
            continue
        try:
            number = float(right)
        except ValueError:
            raise ValueError(
                f"{owner}: valid condition {text!r}: {right!r} is neither a parameter "
                f"({', '.join(param_names)}) nor a number"
            ) from None
        out.append(Condition(text, index[left], op, number, False))
    return tuple(out)


def check_theta(
    conditions: Sequence[Condition], theta: np.ndarray, param_names: Sequence[str], owner: str
) -> None:
    """Raise InvalidTheta naming the first row outside the valid set, and why."""
    theta = np.atleast_2d(np.asarray(theta, dtype=np.float64))
    bad = ~np.all(np.isfinite(theta), axis=1)
    why = ["every parameter must be finite"] * theta.shape[0]
    for c in conditions:
        with np.errstate(invalid="ignore"):
            fails = ~c.holds(theta) & ~bad
        for i in np.flatnonzero(fails):
            why[i] = f"{owner} needs {c.text}"
        bad |= fails
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        values = ", ".join(f"{n}={v:g}" for n, v in zip(param_names, theta[i], strict=True))
        raise InvalidTheta(f"θ ({values}) is not a valid model: {why[i]}")


def check_support(
    conditions: Sequence[Condition],
    low: np.ndarray,
    high: np.ndarray,
    param_names: Sequence[str],
    owner: str,
) -> None:
    """Raise InvalidTheta unless every θ of the box [low, high] is in the valid set.

    An infinite bound is allowed only where no condition constrains that side.
    """
    for c in conditions:
        if not c.holds_on_box(low, high):
            names = [param_names[c.left]] + ([param_names[c.right]] if c.right_is_param else [])
            spans = "; ".join(
                f"{n} ∈ [{low[param_names.index(n)]:g}, {high[param_names.index(n)]:g}]"
                for n in names
            )
            raise InvalidTheta(
                f"the prior can draw invalid models of {owner}: it needs {c.text}, and the "
                f"prior's support allows {spans}; narrow the prior"
            )
