"""Priors over simulator parameters θ.

Two kinds: the paper's box-uniform prior, and independent per-parameter
scipy.stats distributions (for job files). Both sample with an explicit
``numpy.random.Generator`` so a ticket's θ depends on its own stream only.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: scipy.stats continuous distributions a job file may name.
ALLOWED_DISTRIBUTIONS = (
    "uniform",
    "norm",
    "truncnorm",
    "loguniform",
    "lognorm",
    "beta",
    "gamma",
    "expon",
    "triang",
    "halfnorm",
    "cauchy",
    "laplace",
)
_ALIASES = {"normal": "norm", "reciprocal": "loguniform"}


class Prior(ABC):
    """A distribution over θ with named coordinates."""

    names: tuple[str, ...]

    @property
    def dim(self) -> int:
        return len(self.names)

    @abstractmethod
    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` independent draws, shape ``(n, dim)``."""

    @abstractmethod
    def support(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-coordinate (low, high), possibly infinite."""

    @abstractmethod
    def to_spec(self) -> dict[str, Any]:
        """Plain data that :func:`prior_from_spec` turns back into this prior."""

    @abstractmethod
    def log_density(self, theta: np.ndarray) -> np.ndarray:
        """log π(θ) up to a constant, shape ``(n,)`` for θ ``(n, dim)``; −inf outside the
        support (ABC-SMC's importance weights)."""


@dataclass(frozen=True)
class BoxUniform(Prior):
    """θ_i ~ U(low_i, high_i), independently."""

    low: np.ndarray
    high: np.ndarray
    names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        low = np.asarray(self.low, dtype=np.float64).reshape(-1)
        high = np.asarray(self.high, dtype=np.float64).reshape(-1)
        if low.shape != high.shape:
            raise ValueError(f"low has {low.size} entries but high has {high.size}")
        bad = np.flatnonzero(~(np.isfinite(low) & np.isfinite(high)))
        if bad.size:
            i = int(bad[0])
            raise ValueError(
                f"box prior bounds must be finite; coordinate {i}: [{low[i]}, {high[i]}]"
            )
        bad = np.flatnonzero(~(low < high))
        if bad.size:
            i = int(bad[0])
            raise ValueError(f"box prior needs low < high; coordinate {i}: {low[i]} ≥ {high[i]}")
        names = tuple(self.names) or tuple(f"theta{i}" for i in range(low.size))
        if len(names) != low.size:
            raise ValueError(f"{len(names)} names for {low.size} parameters")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)
        object.__setattr__(self, "names", names)

    @classmethod
    def around(cls, theta_star: np.ndarray, names: Sequence[str] = ()) -> BoxUniform:
        """The paper's prior: between θ*/2 and 3θ*/2, the interval ordered for θ* < 0."""
        t = np.asarray(theta_star, dtype=np.float64)
        if np.any(t == 0):
            i = int(np.flatnonzero(t == 0)[0])
            raise ValueError(f"the θ*/2 … 3θ*/2 prior is empty: θ*[{i}] = 0")
        a, b = 0.5 * t, 1.5 * t
        return cls(np.minimum(a, b), np.maximum(a, b), tuple(names))

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return self.low + (self.high - self.low) * rng.random((n, self.low.size))

    def support(self) -> tuple[np.ndarray, np.ndarray]:
        return self.low.copy(), self.high.copy()

    def log_density(self, theta: np.ndarray) -> np.ndarray:
        inside = np.all((theta >= self.low) & (theta <= self.high), axis=-1)
        return np.where(inside, 0.0, -np.inf)

    def to_spec(self) -> dict[str, Any]:
        return {
            "kind": "box",
            "names": list(self.names),
            "low": self.low.tolist(),
            "high": self.high.tolist(),
        }


@dataclass(frozen=True)
class ParamDistribution:
    """One coordinate of an :class:`IndependentPrior`: a named scipy.stats distribution."""

    name: str
    dist: str
    args: Mapping[str, float] = field(default_factory=dict)

    def frozen(self) -> Any:
        dist = _ALIASES.get(self.dist, self.dist)
        if dist not in ALLOWED_DISTRIBUTIONS:
            raise ValueError(
                f"parameter {self.name!r}: unknown distribution {self.dist!r}; "
                f"allowed: {', '.join(ALLOWED_DISTRIBUTIONS)}"
            )
        for key, value in self.args.items():
            if not isinstance(value, (int, float)) or not np.isfinite(value):
                raise ValueError(
                    f"parameter {self.name!r}: argument {key}={value!r} must be a finite number"
                )
        import scipy.stats  # deferred: it costs half a second of start-up

        family = getattr(scipy.stats, dist)
        allowed = [*(family.shapes.split(", ") if family.shapes else []), "loc", "scale"]
        unknown = sorted(set(self.args) - set(allowed))
        if unknown:
            raise ValueError(
                f"parameter {self.name!r}: {dist} takes {', '.join(allowed)}, "
                f"not {', '.join(unknown)}"
            )
        if "scale" in self.args and not self.args["scale"] > 0:
            raise ValueError(
                f"parameter {self.name!r}: {dist} scale = {self.args['scale']!r} must be > 0"
            )
        try:
            frozen = family(**dict(self.args))
            frozen.support()
        except (TypeError, ValueError) as exc:
            raise ValueError(f"parameter {self.name!r}: bad arguments for {dist}: {exc}") from None
        low, high = frozen.support()
        if np.isnan(low) or np.isnan(high) or not low < high:
            raise ValueError(
                f"parameter {self.name!r}: {dist}{dict(self.args)} has an empty support "
                "(is each lower bound below its upper one?)"
            )
        return frozen


class IndependentPrior(Prior):
    """θ_i drawn independently from per-parameter scipy.stats distributions."""

    def __init__(self, params: Sequence[ParamDistribution]) -> None:
        if not params:
            raise ValueError("a prior needs at least one parameter")
        self.params = tuple(params)
        self.names = tuple(p.name for p in self.params)
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"duplicate parameter names in {self.names}")
        self._frozen = [p.frozen() for p in self.params]

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        out = np.empty((n, len(self._frozen)))
        # A draw that overflows is inf, refused as no valid model where θ is checked:
        # scipy's warning would only add a line of its own source to that one line.
        with np.errstate(over="ignore", invalid="ignore"):
            for j, dist in enumerate(self._frozen):
                out[:, j] = dist.rvs(size=n, random_state=rng)
        return out

    def support(self) -> tuple[np.ndarray, np.ndarray]:
        bounds = np.array([d.support() for d in self._frozen], dtype=np.float64)
        return bounds[:, 0].copy(), bounds[:, 1].copy()

    def log_density(self, theta: np.ndarray) -> np.ndarray:
        theta = np.atleast_2d(theta)
        return sum(d.logpdf(theta[:, j]) for j, d in enumerate(self._frozen))

    def to_spec(self) -> dict[str, Any]:
        return {
            "kind": "independent",
            "params": [{"name": p.name, "dist": p.dist, "args": dict(p.args)} for p in self.params],
        }


def prior_from_spec(spec: Mapping[str, Any]) -> Prior:
    """Rebuild a prior from :meth:`Prior.to_spec` data (no code is ever evaluated)."""
    kind = spec.get("kind")
    if kind == "box":
        return BoxUniform(spec["low"], spec["high"], tuple(spec.get("names", ())))
    if kind == "independent":
        return IndependentPrior(
            [
                ParamDistribution(p["name"], p["dist"], dict(p.get("args", {})))
                for p in spec["params"]
            ]
        )
    raise ValueError(f"unknown prior kind {kind!r}; allowed: box, independent")
