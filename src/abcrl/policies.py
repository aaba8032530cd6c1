"""Policies: the uniformly random one, LSPI's linear greedy one, grid value iteration's
and fitted Q-iteration's greedy ones, ε-greedy mixes, users' own.

A policy maps a batch of states, plus ``n_uniforms`` uniforms per row, to
actions. Taking its randomness as uniforms keeps episodes reproducible per row.

Every policy is plain data through :meth:`Policy.to_dict` and
:func:`policy_from_dict`, by ``kind``:

================  ==========================================================
kind              fields
================  ==========================================================
``random``        ``n_actions``
``linear-greedy`` ``basis`` (RBFBasis.to_dict), ``weights`` (n_actions × features)
``grid-greedy``   ``grid`` (Grid.to_dict), ``q`` (n_actions × grid points)
``forest-greedy`` ``n_actions``, ``forest`` (Forest.to_dict: trees over (s, a))
``epsilon-greedy`` ``epsilon`` in [0, 1], ``base`` (a random or greedy policy)
``pkg.mod:Class`` ``params``: a user's Policy subclass, built by its ``from_params``
================  ==========================================================

A user's class is imported only where ``allow`` permits its module (workers:
``--allow``), and only its ``params`` travel: plain data, never code.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np

from abcrl.allow import ANY, Allow, load_class
from abcrl.basis import RBFBasis
from abcrl.checks import check_int, check_real
from abcrl.forest import Forest
from abcrl.grid import Grid
from abcrl.user_errors import PolicyError, raised


class Policy(ABC):
    n_actions: int
    n_uniforms: int

    @abstractmethod
    def act(self, states: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Integer actions ``(n,)`` for states ``(n, D)`` and uniforms ``(n, n_uniforms)``."""

    @abstractmethod
    def to_dict(self) -> dict[str, Any]:
        """Plain arrays and numbers; :func:`policy_from_dict` inverts it."""


@dataclass(frozen=True)
class RandomPolicy(Policy):
    """Each action with probability 1/n_actions, independently at every step."""

    n_actions: int
    n_uniforms: int = 1

    def act(self, states: np.ndarray, u: np.ndarray) -> np.ndarray:
        a = (u[:, 0] * self.n_actions).astype(np.int64)
        return np.minimum(a, self.n_actions - 1, out=a)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "random", "n_actions": self.n_actions}


@dataclass(frozen=True)
class LinearGreedyPolicy(Policy):
    """π(s) = argmax_a φ(s)·w_a over a basis φ; the lowest action wins ties."""

    basis: RBFBasis
    weights: np.ndarray  # (n_actions, n_features)
    n_uniforms: int = 0

    def __post_init__(self) -> None:
        w = np.asarray(self.weights, dtype=np.float64)
        if w.ndim != 2 or w.shape[1] != self.basis.n_features:
            raise ValueError(
                f"weights must have shape (n_actions, {self.basis.n_features}), got {w.shape}"
            )
        if not np.all(np.isfinite(w)):
            bad = tuple(int(i) for i in np.argwhere(~np.isfinite(w))[0])
            raise ValueError(f"policy weights must be finite; weights{list(bad)} = {w[bad]}")
        object.__setattr__(self, "weights", w)

    @property
    def state_dim(self) -> int:
        return self.basis.dim

    @property
    def n_actions(self) -> int:  # type: ignore[override]
        return self.weights.shape[0]

    def q_values(self, states: np.ndarray) -> np.ndarray:
        return linear_q(self.basis.features(checked_states(states, self.state_dim)), self.weights)

    def act(self, states: np.ndarray, u: np.ndarray | None = None) -> np.ndarray:
        return np.argmax(self.q_values(states), axis=1)

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": "linear-greedy",
            "basis": self.basis.to_dict(),
            "weights": self.weights.tolist(),
        }


@dataclass(frozen=True)
class GridGreedyPolicy(Policy):
    """π(s) = argmax_a Q(s, a), Q interpolated multilinearly from a table on a grid
    (abcrl.value_iteration); the lowest action wins ties."""

    grid: Grid
    q: np.ndarray  # (n_actions, grid points)
    n_uniforms: int = 0

    def __post_init__(self) -> None:
        q = np.asarray(self.q, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != self.grid.n_points or q.shape[0] < 1:
            raise ValueError(
                f"q must have shape (n_actions, {self.grid.n_points}) for a grid of "
                f"{self.grid.cells}^{self.grid.dim} points, got {q.shape}"
            )
        if not np.all(np.isfinite(q)):
            raise ValueError("a grid policy's q values must be finite")
        object.__setattr__(self, "q", q)

    @property
    def n_actions(self) -> int:  # type: ignore[override]
        return self.q.shape[0]

    @property
    def state_dim(self) -> int:
        return self.grid.dim

    def q_values(self, states: np.ndarray) -> np.ndarray:
        return self.grid.interpolate(self.q, checked_states(states, self.state_dim))

    def act(self, states: np.ndarray, u: np.ndarray | None = None) -> np.ndarray:
        return np.argmax(self.q_values(states), axis=1)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "grid-greedy", "grid": self.grid.to_dict(), "q": self.q.tolist()}


@dataclass(frozen=True)
class ForestGreedyPolicy(Policy):
    """π(s) = argmax_a Q(s, a), Q a tree ensemble over (s, a) (abcrl.fqi); the lowest
    action wins ties."""

    forest: Forest
    n_actions: int
    n_uniforms: int = 0

    def __post_init__(self) -> None:
        check_int("n_actions", self.n_actions, low=1, high=4096)
        if self.forest.inputs < 2:
            raise ValueError("a forest policy's trees read the state and the action: ≥ 2 inputs")

    @property
    def state_dim(self) -> int:
        return self.forest.inputs - 1

    def q_values(self, states: np.ndarray) -> np.ndarray:
        states = checked_states(states, self.state_dim)
        n = len(states)
        x = np.empty((n * self.n_actions, self.forest.inputs))
        x[:, :-1] = np.repeat(states, self.n_actions, axis=0)
        x[:, -1] = np.tile(np.arange(self.n_actions), n)
        return self.forest.predict(x).reshape(n, self.n_actions)

    def act(self, states: np.ndarray, u: np.ndarray | None = None) -> np.ndarray:
        return np.argmax(self.q_values(states), axis=1)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "forest-greedy", "n_actions": self.n_actions,
                "forest": self.forest.to_dict()}  # fmt: skip


#: What a planner returns: each reads ``state_dim`` state variables and has ``q_values``.
PlannedPolicy = LinearGreedyPolicy | GridGreedyPolicy | ForestGreedyPolicy


@dataclass(frozen=True)
class EpsilonGreedyPolicy(Policy):
    """With probability ε a uniformly random action, else ``base``'s (ε-greedy exploration).

    Its uniforms per row and step: one decides, one picks the random action,
    then ``base``'s own.
    """

    base: Policy
    epsilon: float

    def __post_init__(self) -> None:
        check_real("epsilon", self.epsilon, low=0, high=1)
        if isinstance(self.base, EpsilonGreedyPolicy):
            raise ValueError("an ε-greedy policy's base is random or linear-greedy, not ε-greedy")

    @property
    def n_actions(self) -> int:  # type: ignore[override]
        return self.base.n_actions

    @property
    def n_uniforms(self) -> int:  # type: ignore[override]
        return 2 + self.base.n_uniforms

    def act(self, states: np.ndarray, u: np.ndarray) -> np.ndarray:
        return epsilon_mix(self.base.act(states, u[:, 2:]), u, self.epsilon, self.n_actions)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "epsilon-greedy", "epsilon": self.epsilon, "base": self.base.to_dict()}


def checked_states(states, dim: int) -> np.ndarray:
    """``states`` as (n, dim) floats, or ValueError naming the shape: a planned policy read
    a wrong width silently (a grid's) or failed inside numpy (a basis's)."""
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 2 or states.shape[1] != dim:
        raise ValueError(f"states must be (n, {dim}), got {states.shape}")
    return states


def linear_q(features: np.ndarray, weights) -> np.ndarray:
    """Q-values Σ_j w_aj ψ_j, shape ``(n, A)``, for ``weights[a][j]`` numbers or per-row
    arrays (abcrl.policy_mix).

    An elementwise sum in a fixed order, not BLAS: gemv and gemm round differently,
    and a row's action must not depend on its batch.
    """
    q = np.zeros((features.shape[0], len(weights)))
    for a, per_feature in enumerate(weights):
        col = q[:, a]
        for j, w in enumerate(per_feature):
            col += w * features[:, j]
    return q


def epsilon_mix(greedy: np.ndarray, u: np.ndarray, epsilon, n_actions: int) -> np.ndarray:
    """ε-greedy from the greedy actions: a uniform action (from ``u[:, 1]``) where
    ``u[:, 0]`` < ε; ``epsilon`` a number or one per row."""
    other = np.minimum((u[:, 1] * n_actions).astype(np.int64), n_actions - 1)
    return np.where(u[:, 0] < epsilon, other, greedy)


def linear_greedy(basis: dict[str, Any], weights) -> LinearGreedyPolicy:
    """A linear-greedy policy from its plain fields, wherever they come from (a result's
    policy record, a plan reply, a policy.npz); ValueError if they are not one."""
    return policy_from_dict({"kind": "linear-greedy", "basis": basis, "weights": weights})  # type: ignore[return-value]


class UserPolicy(Policy):
    """The base of a user's policy class, named in data as ``package.module:Class``.

    Implement ``act`` and ``n_actions``/``n_uniforms`` as any policy, a
    classmethod ``from_params(params: dict)`` and ``params() -> dict`` (plain
    numbers, strings, lists: they are what a log and the wire carry).

    Every subclass's ``act`` is checked as it runs: an error it raises, or actions
    that are not ``n`` integers in 0 … n_actions − 1, end the job with one line
    naming the class (PolicyError), not as the simulator's fault or a silent
    out-of-range action.
    """

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "act" in cls.__dict__:
            cls.act = _checked_act(cls.__dict__["act"])  # type: ignore[method-assign]

    @classmethod
    def from_params(cls, params: dict[str, Any]) -> UserPolicy:
        raise NotImplementedError

    def params(self) -> dict[str, Any]:
        raise NotImplementedError

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": f"{type(self).__module__}:{type(self).__qualname__}",
            "params": self.params(),
        }


def _checked_act(act):
    """``act`` with its errors and its actions checked (UserPolicy's docstring)."""

    def checked(self: UserPolicy, states: np.ndarray, u: np.ndarray) -> np.ndarray:
        name = f"{type(self).__module__}:{type(self).__qualname__}"
        try:
            out = act(self, states, u)
        except PolicyError:
            raise
        except (Exception, SystemExit, GeneratorExit) as exc:  # a user's policy's code
            raise PolicyError(f"policy {name} raised {raised(exc)}") from None
        actions = np.asarray(out)
        n = states.shape[0]
        if actions.shape != (n,) or actions.dtype.kind not in "iu":
            raise PolicyError(
                f"policy {name}.act must return {n} integer actions for {n} states, got "
                f"{actions.dtype} of shape {actions.shape}"
            )
        bad = np.flatnonzero((actions < 0) | (actions >= self.n_actions))
        if bad.size:
            raise PolicyError(
                f"policy {name}.act returned action {int(actions[bad[0]])}; allowed "
                f"0 … {self.n_actions - 1}"
            )
        return actions

    checked.__doc__, checked.__name__ = act.__doc__, act.__name__
    return checked


#: Each built-in kind's fields besides ``kind`` (a user's class has ``params``).
_FIELDS = {
    "random": ("n_actions",),
    "linear-greedy": ("basis", "weights"),
    "grid-greedy": ("grid", "q"),
    "forest-greedy": ("n_actions", "forest"),
    "epsilon-greedy": ("epsilon", "base"),
}


def policy_from_dict(d: dict[str, Any], allow: Allow = ANY) -> Policy:
    """The inverse of :meth:`Policy.to_dict`; a user's class only where ``allow`` permits it.

    Raises ValueError (NotAllowed for a module not allowed) naming the problem.
    """
    if not isinstance(d, dict):
        raise ValueError(f"a policy must be a table with a kind, got {d!r}")
    kind = d.get("kind")
    fields = _FIELDS.get(kind, ("params",)) if isinstance(kind, str) else ()
    extra = sorted(str(k) for k in d if k != "kind" and k not in fields)
    if fields and extra:
        raise ValueError(
            f"policy kind {kind!r} has no field {extra[0]!r}; its fields: {', '.join(fields)}"
        )
    try:
        if kind == "random":
            return RandomPolicy(check_int("n_actions", d["n_actions"], low=1))
        if kind == "linear-greedy":
            return LinearGreedyPolicy(
                RBFBasis.from_dict(d["basis"]), np.asarray(d["weights"], dtype=np.float64)
            )
        if kind == "grid-greedy":
            return GridGreedyPolicy(Grid.from_dict(d["grid"]), np.asarray(d["q"], np.float64))
        if kind == "forest-greedy":
            return ForestGreedyPolicy(Forest.from_dict(d["forest"]), d["n_actions"])
        if kind == "epsilon-greedy":
            return EpsilonGreedyPolicy(policy_from_dict(d["base"], allow), d["epsilon"])
    except KeyError as exc:
        raise ValueError(f"policy kind {kind!r} needs the field {exc.args[0]!r}") from None
    if isinstance(kind, str) and ":" in kind:
        cls = load_class(kind, allow, UserPolicy, "policy")
        params = d.get("params", {})
        if not isinstance(params, dict):
            raise ValueError(f"policy {kind!r}: params must be a table, got {params!r}")
        try:
            policy = cls.from_params(params)
        except Exception as exc:  # a user's code: whatever it raises is bad input here
            why = f"policy {kind!r}: from_params({params!r:.200}) failed: {exc}"
            raise ValueError(why) from None
        if not isinstance(policy, Policy):
            raise ValueError(f"policy {kind!r}: from_params returned {type(policy).__name__}")
        return policy
    raise ValueError(
        f"unknown policy kind {kind!r}; allowed: random, linear-greedy, grid-greedy, "
        "forest-greedy, epsilon-greedy, package.module:Class"
    )
