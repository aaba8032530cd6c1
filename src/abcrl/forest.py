"""An ensemble of regression trees as plain arrays: what fitted Q-iteration's policy holds.

The trees read inputs x = (s₁ … s_D, a): the state and the action's number.
Every node is one row of ``nodes`` ``(N, 3)``:

=========  ===============================================  ==================
column     internal node                                    leaf
=========  ===============================================  ==================
feature    the input it splits on, 0 … inputs − 1           −1
split      the threshold: x ≤ split goes left               the leaf's value
child      the left child's row; the right one is child+1   0
=========  ===============================================  ==================

``roots`` holds each tree's root row. A child's row is always after its
parent's, so every descent ends. The forest's value at x is the mean of the
trees' leaf values. Inputs are rounded to float32 before they are compared, as
scikit-learn's trees compare them, so the arrays answer what the fitted trees
would. Plain numbers, no estimator object: they travel on the wire and into
result.json like LSPI's weights.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from abcrl.checks import check_int

#: Most nodes one forest may have (its rows travel in one message: 24 bytes each).
MAX_FOREST_NODES = 1 << 19
#: Most trees one forest may have.
MAX_TREES = 1024
#: Deepest leaf a tree may have: acting costs a gather per level. scikit-learn's fully
#: grown extra-trees on 30,000 samples reach about 40.
MAX_FOREST_DEPTH = 256


@dataclass(frozen=True)
class Forest:
    inputs: int
    roots: np.ndarray  # (trees,) int
    nodes: np.ndarray  # (N, 3): feature, split, child

    def __post_init__(self) -> None:
        check_int("forest inputs", self.inputs, low=1)
        nodes = np.asarray(self.nodes, dtype=np.float64)
        roots = np.asarray(self.roots)
        if nodes.ndim != 2 or nodes.shape[1] != 3 or not 0 < len(nodes) <= MAX_FOREST_NODES:
            raise ValueError(
                f"a forest's nodes must have shape (N, 3) with 1 ≤ N ≤ {MAX_FOREST_NODES}, "
                f"got {nodes.shape}"
            )
        if roots.ndim != 1 or not 0 < roots.size <= MAX_TREES:
            raise ValueError(f"a forest has 1 … {MAX_TREES} roots, got shape {roots.shape}")
        if not np.all(np.isfinite(nodes)):
            raise ValueError("a forest's nodes must be finite numbers")
        feature, child = nodes[:, 0], nodes[:, 2]
        rows = np.arange(len(nodes))
        if not (
            np.all(feature == np.round(feature))
            and np.all(child == np.round(child))
            and np.all(roots == np.round(roots))
        ):
            raise ValueError("a forest's feature, child and roots must be whole numbers")
        inner = feature >= 0
        if np.any(feature < -1) or np.any(feature >= self.inputs):
            raise ValueError(f"a forest's features must be −1 (leaf) or 0 … {self.inputs - 1}")
        if np.any(child[inner] <= rows[inner]) or np.any(child[inner] + 1 >= len(nodes)):
            raise ValueError("a forest node's children must be rows after it, within the nodes")
        if np.any(roots < 0) or np.any(roots >= len(nodes)):
            raise ValueError(f"a forest's roots must be rows 0 … {len(nodes) - 1}")
        level = np.unique(roots.astype(np.int64))
        for _ in range(MAX_FOREST_DEPTH):  # walk the levels: children are rows after parents
            inner_at = level[inner[level]]
            if not inner_at.size:
                break
            left = child[inner_at].astype(np.int64)
            level = np.unique(np.concatenate([left, left + 1]))
        else:
            if inner[level].any():
                raise ValueError(f"a forest's trees may be at most {MAX_FOREST_DEPTH} levels deep")
        object.__setattr__(self, "nodes", nodes)
        object.__setattr__(self, "roots", roots.astype(np.int64))
        object.__setattr__(self, "inputs", int(self.inputs))

    @property
    def trees(self) -> int:
        return self.roots.size

    def leaves(self, x: np.ndarray) -> np.ndarray:
        """The leaf row each input reaches in each tree, ``(m, trees)``.

        All paths descend a level at a time; a leaf's descent arrays point back at
        itself, so paths that have arrived stay put and are set aside every few levels
        (fewer array copies than after every level).
        """
        x = np.asarray(x, dtype=np.float64).reshape(-1, self.inputs)
        flat = x.astype(np.float32).astype(np.float64).reshape(-1)  # as scikit-learn compares
        is_leaf, feature, split, child = self._descent()
        m = len(x)
        out = np.empty(m * self.trees, dtype=np.int64)
        node = np.tile(self.roots, m)
        at = np.repeat(np.arange(m) * self.inputs, self.trees)  # each path's input, flat
        path = np.arange(node.size)
        while node.size:
            for _ in range(4):
                node = child[node] + (flat[at + feature[node]] > split[node])
            done = is_leaf[node]
            if done.any():
                out[path[done]] = node[done]
                keep = ~done
                node, at, path = node[keep], at[keep], path[keep]
        return out.reshape(m, self.trees)

    def _descent(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """is_leaf, and feature, split, child with every leaf sending a path to itself (made
        once, on first use)."""
        cached = self.__dict__.get("_cached")
        if cached is None:
            is_leaf = self.nodes[:, 0] < 0
            feature = np.where(is_leaf, 0, self.nodes[:, 0]).astype(np.int64)
            split = np.where(is_leaf, np.inf, self.nodes[:, 1])
            child = np.where(is_leaf, np.arange(len(self.nodes)), self.nodes[:, 2])
            cached = (is_leaf, feature, split, child.astype(np.int64))
            object.__setattr__(self, "_cached", cached)
        return cached

    def predict(self, x: np.ndarray) -> np.ndarray:
        """The mean of the trees' leaf values at each input, ``(m,)``."""
        return self.nodes[self.leaves(x), 1].sum(axis=1) / self.trees

    def to_dict(self) -> dict[str, Any]:
        return {"inputs": self.inputs, "roots": self.roots.tolist(), "nodes": self.nodes.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Forest:
        if not isinstance(d, dict):
            raise ValueError(f"a forest must be a table of inputs, roots and nodes, got {d!r:.80}")
        extra = sorted(str(k) for k in d if k not in ("inputs", "roots", "nodes"))
        if extra:
            raise ValueError(f"a forest has no field {extra[0]!r}; its fields: inputs, roots, "
                             "nodes")  # fmt: skip
        try:
            inputs = d["inputs"]
            if isinstance(inputs, np.ndarray) and inputs.ndim == 0:
                inputs = inputs.item()  # policy.npz holds it as a 0-d array
            roots, nodes = _numbers("roots", d["roots"]), _numbers("nodes", d["nodes"])
        except KeyError as exc:
            raise ValueError(f"a forest needs the field {exc.args[0]!r}") from None
        check_int("forest inputs", inputs, low=1)
        return cls(inputs, roots, nodes)


def _numbers(name: str, value: Any) -> np.ndarray:
    """A real array, or ValueError naming the field (strings, objects, complex, numbers beyond
    float range)."""
    try:
        arr = np.asarray(value)
        if arr.dtype.kind not in "iuf":
            raise TypeError(f"of {arr.dtype}")
        return arr.astype(np.float64)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ValueError(f"a forest's {name} must be an array of real numbers ({exc})") from None


def from_trees(
    inputs: int,
    left: Sequence[np.ndarray],
    right: Sequence[np.ndarray],
    feature: Sequence[np.ndarray],
    threshold: Sequence[np.ndarray],
    value: Sequence[np.ndarray],
) -> Forest:
    """A Forest from per-tree node arrays in scikit-learn's layout (children −1 at a leaf,
    root 0), renumbered breadth-first so that each right child follows its left one."""
    rows: list[np.ndarray] = []
    roots = []
    base = 0
    for lf, rt, ft, th, val in zip(left, right, feature, threshold, value, strict=True):
        order = [np.array([0])]  # old ids, level by level, in their new order
        while True:
            level = order[-1]
            inner = level[lf[level] >= 0]
            if not inner.size:
                break
            order.append(np.column_stack([lf[inner], rt[inner]]).reshape(-1))
        old = np.concatenate(order)
        new = np.empty(len(lf), dtype=np.int64)
        new[old] = base + np.arange(old.size)
        inner = lf[old] >= 0
        tree = np.zeros((old.size, 3))
        tree[:, 0] = np.where(inner, ft[old], -1)
        tree[:, 1] = np.where(inner, th[old], val[old])
        tree[inner, 2] = new[lf[old][inner]]
        rows.append(tree)
        roots.append(base)
        base += old.size
    return Forest(inputs, np.array(roots), np.concatenate(rows))
