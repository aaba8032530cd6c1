"""Plain arithmetic over θ's names, parsed and checked, never ``eval``-ed.

A job file may say how an environment's derived constants follow θ
(``derive = { total_mass = "masspole + masscart" }``). The text comes from a
file that may have travelled, so it is read as a tree of numbers, θ names and
``+ - * / **``, nothing else: no calls, no attributes, no other names.
"""

from __future__ import annotations

import ast
import operator
from collections.abc import Callable, Mapping, Sequence

_BINARY: dict[type, Callable[[float, float], float]] = {
    ast.Add: operator.add,
    ast.Sub: operator.sub,
    ast.Mult: operator.mul,
    ast.Div: operator.truediv,
    ast.Pow: operator.pow,
}
_UNARY: dict[type, Callable[[float], float]] = {ast.USub: operator.neg, ast.UAdd: operator.pos}
MAX_LENGTH = 200

Formula = Callable[[Mapping[str, float]], float]


def parse(text: str, names: Sequence[str], owner: str) -> Formula:
    """A function of θ (name → value) computing ``text``; a ValueError names what is not allowed."""
    allowed = f"numbers, the θ names ({', '.join(names)}) and + - * / ** with parentheses"
    if not isinstance(text, str) or not text.strip() or len(text) > MAX_LENGTH:
        raise ValueError(f"{owner}: {text!r} is not a formula of up to {MAX_LENGTH} characters")
    try:
        tree = ast.parse(text.strip(), mode="eval").body
    except SyntaxError:
        raise ValueError(f"{owner}: {text!r} does not parse; a formula has {allowed}") from None

    def build(node: ast.AST) -> Formula:
        if isinstance(node, ast.Constant) and type(node.value) in (int, float):
            value = float(node.value)
            return lambda theta: value
        if isinstance(node, ast.Name) and node.id in names:
            name = node.id
            return lambda theta: theta[name]
        if isinstance(node, ast.BinOp) and type(node.op) in _BINARY:
            op, left, right = _BINARY[type(node.op)], build(node.left), build(node.right)
            return lambda theta: op(left(theta), right(theta))
        if isinstance(node, ast.UnaryOp) and type(node.op) in _UNARY:
            op1, operand = _UNARY[type(node.op)], build(node.operand)
            return lambda theta: op1(operand(theta))
        what = node.id if isinstance(node, ast.Name) else ast.unparse(node)
        raise ValueError(f"{owner}: {what!r} in {text!r} is not allowed; a formula has {allowed}")

    return build(tree)
