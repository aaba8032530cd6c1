"""msgpack on the wire, validated field by field; one typed error for every refusal.

Every message is a msgpack map ``{"v": 1, "type": ..., <fields>}``. Arrays
travel as ``{"dtype": "<f8", "shape": [...], "data": <bytes>}``. Nothing is
ever unpickled or evaluated. :func:`unpack` either returns a dict whose every
field has been checked (type, range, shape, dtype, finiteness) or raises
:class:`ProtocolError` with a short machine-readable ``reason``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping
from typing import Any

import msgpack
import numpy as np

from abcrl.limits import MAX_MESSAGE_BYTES
from abcrl.plain import field_types

VERSION = 1
#: Refuse anything larger before parsing it.
_ALLOWED_DTYPES = {"<f8": np.float64, "<i8": np.int64, "|b1": np.bool_}


class ProtocolError(ValueError):
    """A message was refused. ``reason`` is one of a small fixed set, for counting."""

    REASONS = ("oversize", "malformed", "version", "type", "field", "job", "lease", "duplicate")

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


Validator = Callable[[Any, str], Any]


def _fail(path: str, what: str) -> ProtocolError:
    return ProtocolError("field", f"{path}: {what}")


def text(max_len: int = 256, pattern: str | None = None) -> Validator:
    rx = re.compile(pattern) if pattern else None

    def check(v: Any, path: str) -> str:
        if not isinstance(v, str):
            raise _fail(path, f"expected text, got {type(v).__name__}")
        if len(v) > max_len:
            raise _fail(path, f"longer than {max_len} characters")
        if rx is not None and not rx.fullmatch(v):
            raise _fail(path, f"{v[:40]!r} does not match {pattern}")
        return v

    return check


def integer(lo: int = -(2**63), hi: int = 2**63 - 1) -> Validator:
    def check(v: Any, path: str) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise _fail(path, f"expected an integer, got {type(v).__name__}")
        if not lo <= v <= hi:
            raise _fail(path, f"{v} outside [{lo}, {hi}]")
        return v

    return check


def number(
    lo: float = -math.inf, hi: float = math.inf, *, open_lo: bool = False, open_hi: bool = False
) -> Validator:
    def check(v: Any, path: str) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise _fail(path, f"expected a number, got {type(v).__name__}")
        v = float(v)
        if not math.isfinite(v):
            raise _fail(path, f"{v} is not finite")
        if v < lo or v > hi or (open_lo and v == lo) or (open_hi and v == hi):
            raise _fail(
                path, f"{v} outside {'(' if open_lo else '['}{lo}, {hi}{')' if open_hi else ']'}"
            )
        return v

    return check


def boolean() -> Validator:
    def check(v: Any, path: str) -> bool:
        if not isinstance(v, bool):
            raise _fail(path, f"expected true/false, got {type(v).__name__}")
        return v

    return check


def one_of(*values: str) -> Validator:
    def check(v: Any, path: str) -> str:
        if v not in values:
            raise _fail(path, f"{str(v)[:40]!r} is not one of {', '.join(values)}")
        return v

    return check


def listof(item: Validator, max_len: int = 1024) -> Validator:
    def check(v: Any, path: str) -> list:
        if not isinstance(v, list):
            raise _fail(path, f"expected a list, got {type(v).__name__}")
        if len(v) > max_len:
            raise _fail(path, f"more than {max_len} items")
        return [item(x, f"{path}[{i}]") for i, x in enumerate(v)]

    return check


def mapping(
    schema: Mapping[str, Validator], optional: Mapping[str, Validator] | None = None
) -> Validator:
    optional = optional or {}

    def check(v: Any, path: str) -> dict:
        if not isinstance(v, dict):
            raise _fail(path, f"expected a map, got {type(v).__name__}")
        extra = set(v) - set(schema) - set(optional)
        if extra:
            raise _fail(path, f"unknown field {sorted(map(str, extra))[0]!r}")
        out = {}
        for key, sub in schema.items():
            if key not in v:
                raise _fail(path, f"missing field {key!r}")
            out[key] = sub(v[key], f"{path}.{key}")
        for key, sub in optional.items():
            if key in v:
                out[key] = sub(v[key], f"{path}.{key}")
        return out

    return check


def settings(cls: type) -> Validator:
    """A settings dataclass as plain data (abcrl.plain): any of its fields, each of its
    scalar type (a missing one keeps its default); the values are the class's to check,
    when the receiver builds it."""
    scalar = {bool: boolean(), int: integer(), float: number(), str: text()}
    return mapping(
        {},
        optional={
            name: scalar[kind] if kind in scalar else settings(kind)
            for name, kind in field_types(cls).items()
        },
    )


def plain(max_items: int = 1 << 20, max_depth: int = 8) -> Validator:
    """Any plain data — maps with text keys, lists, finite numbers, text, booleans — of
    at most ``max_items`` values in all, nested at most ``max_depth`` deep: what a
    user's policy parameters may be (its class checks the values)."""
    key = text(128)

    def check(v: Any, path: str) -> Any:
        budget = [max_items]

        def walk(x: Any, where: str, depth: int) -> Any:
            budget[0] -= 1
            if budget[0] < 0:
                raise _fail(path, f"more than {max_items} values")
            if depth > max_depth:
                raise _fail(where, f"nested deeper than {max_depth}")
            if isinstance(x, dict):
                return {key(k, where): walk(y, f"{where}.{k}", depth + 1) for k, y in x.items()}
            if isinstance(x, list):
                return [walk(y, f"{where}[{i}]", depth + 1) for i, y in enumerate(x)]
            if isinstance(x, (bool, str)):
                return text(1 << 16)(x, where) if isinstance(x, str) else x
            if isinstance(x, int):  # an integer stays one (a grid's cells, n_actions)
                number()(x, where)
                return x
            if isinstance(x, float):
                return number()(x, where)
            raise _fail(where, f"expected plain data, got {type(x).__name__}")

        return walk(v, path, 0)

    return check


def str_to_number(max_items: int = 16) -> Validator:
    """A small map of names to finite numbers (scipy.stats arguments)."""
    key = text(32, r"[A-Za-z_][A-Za-z0-9_]*")
    val = number()

    def check(v: Any, path: str) -> dict:
        if not isinstance(v, dict) or len(v) > max_items:
            raise _fail(path, f"expected a map of at most {max_items} numbers")
        return {key(k, f"{path} key"): val(x, f"{path}.{k}") for k, x in v.items()}

    return check


def str_map(value: Validator, max_items: int = 64) -> Validator:
    """A small map of names (identifiers) to values of one kind."""
    key = text(128, r"[A-Za-z_][A-Za-z0-9_]*")

    def check(v: Any, path: str) -> dict:
        if not isinstance(v, dict) or len(v) > max_items:
            raise _fail(path, f"expected a map of at most {max_items} items")
        return {key(k, f"{path} key"): value(x, f"{path}.{k}") for k, x in v.items()}

    return check


def array(
    dtype: str = "<f8", ndim: int = 1, max_elems: int = 10_000_000, finite: bool = True
) -> Validator:
    """An array map decoded to a (writable) numpy array, every property checked."""

    def check(v: Any, path: str) -> np.ndarray:
        if not isinstance(v, dict) or set(v) != {"dtype", "shape", "data"}:
            raise _fail(path, "expected an array map {dtype, shape, data}")
        if v["dtype"] != dtype or dtype not in _ALLOWED_DTYPES:
            raise _fail(path, f"dtype {str(v['dtype'])[:16]!r}, expected {dtype!r}")
        shape = v["shape"]
        if (
            not isinstance(shape, list)
            or len(shape) != ndim
            or not all(
                isinstance(s, int) and not isinstance(s, bool) and 0 <= s <= max_elems
                for s in shape
            )  # each side too: (0, 2**63 − 1) has 0 elements, and numpy cannot shape it
        ):
            raise _fail(path, f"shape must be {ndim} integers in 0 … {max_elems}")
        n = math.prod(shape)
        if n > max_elems:
            raise _fail(path, f"{n} elements, more than {max_elems}")
        data = v["data"]
        np_dtype = np.dtype(_ALLOWED_DTYPES[dtype])
        if not isinstance(data, bytes) or len(data) != n * np_dtype.itemsize:
            raise _fail(path, f"data must be {n * np_dtype.itemsize} bytes")
        arr = np.frombuffer(data, dtype=np_dtype).reshape(shape).copy()
        if finite and np_dtype.kind == "f" and not np.all(np.isfinite(arr)):
            raise _fail(path, "non-finite values")
        return arr

    return check


def encode_array(a: np.ndarray, dtype: str | None = None) -> dict:
    """The wire map of an array; by default booleans stay booleans and the rest is float64."""
    if dtype is None:
        dtype = "|b1" if np.asarray(a).dtype == np.bool_ else "<f8"
    arr = np.ascontiguousarray(a, dtype=_ALLOWED_DTYPES[dtype])
    return {"dtype": dtype, "shape": list(arr.shape), "data": arr.tobytes()}


def pack(kind: str, body: Mapping[str, Any]) -> bytes:
    return msgpack.packb({"v": VERSION, "type": kind, **body}, use_bin_type=True)


def unpack(
    data: bytes, schemas: Mapping[str, Validator], *, max_bytes: int = MAX_MESSAGE_BYTES
) -> tuple[str, dict]:
    """(type, checked fields) of one message whose type is a key of ``schemas``."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError("malformed", "payload is not bytes")
    if len(data) > max_bytes:
        raise ProtocolError("oversize", f"{len(data)} bytes, limit {max_bytes}")
    try:
        msg = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True, use_list=True)
    except Exception as exc:  # msgpack raises a zoo of types on garbage
        raise ProtocolError("malformed", f"not msgpack: {type(exc).__name__}") from None
    if not isinstance(msg, dict):
        raise ProtocolError("malformed", "not a map")
    if msg.get("v") != VERSION:
        raise ProtocolError("version", f"version {str(msg.get('v'))[:16]!r}, expected {VERSION}")
    kind = msg.get("type")
    if not isinstance(kind, str) or kind not in schemas:
        raise ProtocolError("type", f"type {str(kind)[:32]!r}, expected {', '.join(schemas)}")
    body = {k: v for k, v in msg.items() if k not in ("v", "type")}
    return kind, schemas[kind](body, kind)
