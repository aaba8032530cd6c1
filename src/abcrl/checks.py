"""Validation helpers, one per kind of value: settings, job files and flags share them.

Each returns the value (an ``int``, a ``float``) or raises :class:`BadValue`, a
ValueError whose text names the value, what it got and what is allowed, e.g.
``n_sam must be an integer ≥ 1, got 0``. A bool is never an integer here
(``True`` is not a count). Command-line parsers wrap them (abcrl.cli.options),
job files prefix the file and the field (abcrl.files.jobfile).
"""

from __future__ import annotations

import math
import numbers


class BadValue(ValueError):
    """``name`` got ``value``; ``allowed`` says what it may be (e.g. "an integer ≥ 1")."""

    def __init__(self, name: str, value: object, allowed: str, note: str = "") -> None:
        super().__init__(f"{name} must be {allowed}, got {value!r}{note}")
        self.name, self.value, self.allowed, self.note = name, value, allowed, note

    def __reduce__(self):  # crosses process pools whole
        return BadValue, (self.name, self.value, self.allowed, self.note)


def check_int(name: str, value: object, *, low: int | None = None, high: int | None = None) -> int:
    """An integer (not a bool) with ``low ≤ value ≤ high`` where given."""
    # The message is made on failure only: this runs once per ticket.
    if (
        not isinstance(value, numbers.Integral)
        or isinstance(value, bool)
        or (low is not None and value < low)
        or (high is not None and value > high)
    ):
        allowed = _range("an integer", low, high, low_open=False, high_open=False)
        raise BadValue(name, value, allowed)
    return int(value)


def check_real(
    name: str,
    value: object,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    note: str = "",
) -> float:
    """A finite real number (not a bool) in the interval given by ``low``/``high``.

    ``low_open``/``high_open`` exclude the bound itself, e.g. ``low=0, low_open=True``
    is "> 0". ``note`` is appended to the error (why the bound is what it is).
    """
    allowed = _range("a finite number", low, high, low_open=low_open, high_open=high_open)
    if not isinstance(value, numbers.Real) or isinstance(value, bool):
        raise BadValue(name, value, allowed, note)
    v = float(value)
    ok = math.isfinite(v)
    if ok and low is not None:
        ok = v > low if low_open else v >= low
    if ok and high is not None:
        ok = v < high if high_open else v <= high
    if not ok:
        raise BadValue(name, value, allowed, note)
    return v


def check_choice(name: str, value: object, choices: tuple[str, ...] | list[str]) -> str:
    if value not in choices:
        raise BadValue(name, value, " or ".join(repr(c) for c in choices))
    return str(value)


def _shown(bound) -> str:
    return "2⁶³ − 1" if bound == 2**63 - 1 else str(bound)  # the largest signed 64-bit integer


def _range(kind: str, low, high, *, low_open: bool, high_open: bool) -> str:
    low, high = (None if b is None else _shown(b) for b in (low, high))
    if low is not None and high is not None:
        if not low_open and not high_open and kind == "an integer":
            return f"{kind} in {low} … {high}"
        left, right = ("(" if low_open else "["), (")" if high_open else "]")
        return f"{kind} in {left}{low}, {high}{right}"
    if low is not None:
        return f"{kind} {'>' if low_open else '≥'} {low}"
    if high is not None:
        return f"{kind} {'<' if high_open else '≤'} {high}"
    return kind
