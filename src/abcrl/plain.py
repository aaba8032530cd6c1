"""Settings dataclasses as plain data (dicts of numbers, strings, bools) and back, generically.

One encoding for every settings class, nested ones included: the journal, job
specs and the wire all go through :func:`to_plain` / :func:`from_plain`, so a
new field travels everywhere without touching any of them. Values are checked
by the class itself (its ``__post_init__``); here only the shape is: unknown
or missing fields and non-scalar values raise ValueError.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from functools import cache
from typing import Any, TypeVar

T = TypeVar("T")

#: The scalar types a settings field may have (as annotated).
SCALARS = (bool, int, float, str)


def to_plain(obj: Any) -> dict[str, Any]:
    """``obj``'s fields as a dict; nested settings as nested dicts."""
    return dataclasses.asdict(obj)


def from_plain(cls: type[T], d: Any, where: str = "") -> T:
    """``cls(**d)`` with nested settings built the same way; fields missing from ``d`` keep
    their defaults. Raises ValueError naming the field for unknown fields or wrong shapes."""
    if not isinstance(d, dict):
        raise ValueError(f"{where or cls.__name__} must be a table of fields, got {d!r}")
    kinds = field_types(cls)
    unknown = sorted(set(d) - set(kinds))
    if unknown:
        raise ValueError(f"{where or cls.__name__}: unknown field {unknown[0]!r}")
    values = {}
    for name, value in d.items():
        kind = kinds[name]
        path = f"{where}.{name}" if where else name
        if dataclasses.is_dataclass(kind):
            values[name] = from_plain(kind, value, path)
        elif isinstance(value, (dict, list)):
            raise ValueError(f"{path} must be a number, a string or a bool, got {value!r}")
        else:
            values[name] = value
    try:
        return cls(**values)
    except TypeError as exc:
        raise ValueError(f"{where or cls.__name__}: {exc}") from None


def count_values(d: Any) -> int:
    """The values in plain data, containers included (what the wire's budget counts)."""
    if isinstance(d, dict):
        return 1 + sum(count_values(v) for v in d.values())
    if isinstance(d, (list, tuple)):
        return 1 + sum(count_values(v) for v in d)
    return 1


@cache
def field_types(cls: type) -> dict[str, type]:
    """Each init field's type: a scalar type, a union of them, or a nested settings class."""
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        kind = hints[f.name]
        union = typing.get_origin(kind) is types.UnionType  # e.g. a stride: int | str
        if union and all(k in SCALARS for k in typing.get_args(kind)):
            out[f.name] = kind
            continue
        if not (kind in SCALARS or dataclasses.is_dataclass(kind)):
            raise TypeError(f"{cls.__name__}.{f.name}: {kind!r} is not a plain settings type")
        out[f.name] = kind
    return out
