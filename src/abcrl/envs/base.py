"""The simulator interface: what a parametrised simulator class must declare.

A simulator is stateless. Every call works on a batch of ``n`` rows, and every
row carries its own parameter vector θ, so one call can step many candidate
models in lockstep. Randomness is passed in as uniforms in [0, 1) drawn by the
caller: that keeps a row's trajectory a pure function of its own random stream,
whatever else shares the batch (docs/algorithm.md#tickets). Array shapes are batch-first;
the engine passes Fortran-ordered arrays so that each column is contiguous.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar

import numpy as np

from abcrl.envs.valid import Condition, InvalidTheta, check_support, parse
from abcrl.envs.valid import check_theta as _check_rows
from abcrl.priors import BoxUniform, Prior


class Simulator(ABC):
    """A class of parametrised episodic simulators {μ_θ} with discrete actions.

    Subclasses set the class attributes and implement :meth:`reset`,
    :meth:`step` and :meth:`state_bounds`.
    """

    #: Registry name, e.g. ``"mountain-car"``.
    name: ClassVar[str]
    #: Names of the entries of θ, in order.
    param_names: ClassVar[tuple[str, ...]]
    #: The "real" environment's parameters θ*, aligned with ``param_names``.
    theta_star: ClassVar[tuple[float, ...]]
    #: Names of the state variables, in order.
    state_names: ClassVar[tuple[str, ...]]
    #: Number of discrete actions; actions are ``0 … n_actions − 1``.
    n_actions: ClassVar[int]
    #: (r_min, r_max): bounds on a single step's reward, used for U_range.
    reward_range: ClassVar[tuple[float, float]]
    #: Uniforms consumed per episode by :meth:`reset` and per step by :meth:`step`.
    reset_uniforms: ClassVar[int]
    step_uniforms: ClassVar[int]
    #: θ's valid set, as conditions "PARAM OP PARAM" or "PARAM OP NUMBER" (OP one of
    #: < <= > >=), e.g. ("x_min < x_max", "dt >= 1e-4"); every θ must also be finite.
    valid: ClassVar[tuple[str, ...]] = ()
    #: The engine drops finished rows from the batch once fewer than this fraction of
    #: its rows are live. A simulator whose per-batch setup is costly (the gymnasium
    #: adapter's vector environment, built for each batch) asks for it less often.
    compact_below: ClassVar[float] = 0.75

    @property
    def n_params(self) -> int:
        return len(self.param_names)

    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    def theta_star_array(self) -> np.ndarray:
        return np.asarray(self.theta_star, dtype=np.float64)

    def check_theta(self, theta: np.ndarray) -> None:
        """Raise InvalidTheta (a ValueError) unless every row of θ is a valid model.

        Valid: finite, the declared :attr:`valid` conditions hold, and the state box
        is non-empty (the planner's starts and the RBF grid live in it).
        """
        theta = np.atleast_2d(np.asarray(theta, dtype=np.float64))
        if theta.shape[-1] != self.n_params:
            raise InvalidTheta(
                f"θ has {theta.shape[-1]} entries, {self.name} needs {self.n_params}"
            )
        _check_rows(self._conditions(), theta, self.param_names, self.name)
        low, high = self.state_bounds(theta)
        empty = ~np.all(np.isfinite(low) & np.isfinite(high) & (low < high), axis=-1)
        if empty.any():
            i = int(np.flatnonzero(empty)[0])
            raise InvalidTheta(
                f"θ = {theta[i].tolist()} gives {self.name} the state box "
                f"{low[i].tolist()} … {high[i].tolist()}, which is not a finite non-empty box"
            )

    def check_prior(self, prior: Prior) -> None:
        """Raise InvalidTheta if the prior's support reaches outside the valid set.

        Refusing the prior up front means no worker meets an invalid model mid-job.
        """
        low, high = prior.support()
        low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
        check_support(self._conditions(), low, high, self.param_names, self.name)
        cost = self.step_cost(low, high)
        if not np.isfinite(cost):
            raise InvalidTheta(
                f"the prior's support gives {self.name} steps of unbounded cost; narrow the prior"
            )

    def step_cost(self, low: np.ndarray, high: np.ndarray) -> float:
        """The most one :meth:`step` can cost, in plain steps, for θ in the box [low, high].

        The limits count real work: a simulator that integrates in substeps (the
        pendulum) says how many, so a prior cannot smuggle in a billion of them.
        """
        return 1.0

    def _conditions(self) -> tuple[Condition, ...]:
        return parse(tuple(self.valid), tuple(self.param_names), self.name)

    def default_prior(self) -> Prior:
        """The paper's prior (§4.1): each θ_i uniform between θ*_i/2 and 3θ*_i/2."""
        return BoxUniform.around(self.theta_star_array(), names=self.param_names)

    @abstractmethod
    def state_bounds(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Box (low, high) of states for the model θ, shapes ``theta.shape[:-1] + (D,)``.

        Used for the RBF grid and for the planner's uniform start states.
        """

    @abstractmethod
    def reset(self, theta: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Start states ``(n, D)`` from θ ``(n, P)`` and uniforms ``(n, reset_uniforms)``."""

    @abstractmethod
    def step(
        self, theta: np.ndarray, state: np.ndarray, action: np.ndarray, u: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One transition for every row.

        Takes θ ``(n, P)``, states ``(n, D)``, integer actions ``(n,)`` and uniforms
        ``(n, step_uniforms)``; returns next states ``(n, D)``, rewards ``(n,)`` and a
        boolean ``terminal`` ``(n,)`` (the episode ended inside the model, as opposed to
        being cut by the horizon).
        """

    def describe(self) -> dict:
        """Plain-data description, for reports and job specs."""
        return {
            "name": self.name,
            "param_names": list(self.param_names),
            "theta_star": list(self.theta_star),
            "state_names": list(self.state_names),
            "n_actions": self.n_actions,
            "reward_range": list(self.reward_range),
        }


def columns(n: int, *cols: np.ndarray) -> np.ndarray:
    """Stack 1-D columns into a Fortran-ordered ``(n, len(cols))`` array."""
    out = np.empty((n, len(cols)), dtype=np.float64, order="F")
    for j, c in enumerate(cols):
        out[:, j] = c
    return out
