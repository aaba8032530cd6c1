"""A batch of rows stepped by a gymnasium environment's vector entry point.

gymnasium ships numpy-vectorised versions of some environments (CartPole-v1's
``vector_entry_point`` is ``CartPoleVectorEnv``): one ``step`` moves all its
``num_envs`` copies. Its constants are attributes used in numpy expressions,
as in the one-copy environment, so an array of one value per row serves as
well as a number: the instance for a batch is built by the class's own
``__init__`` with θ's columns pinned (abcrl.envs.gym_build), and every row
steps in its own θ.

Two things differ from the one-copy environment, and abcrl handles both:

- **Reset.** The vector environment draws every copy's start state from its
  generator in one call. A stand-in generator hands it the rows' own uniforms
  (``uniform`` is the one draw it offers), so a row's start depends on its own
  stream alone, whatever shares the batch. The number of uniforms a row needs
  is read from that call (CartPole: 4).
- **Autoreset.** The vector environment restarts a copy the step after it
  ended. abcrl sets every row's state before each step and clears the flag of
  ended copies (``prev_done``), so nothing restarts; a step may draw no random
  numbers at all.

Whether an environment fits is not assumed: :func:`open_stepper` says why not,
and abcrl.envs.gym_adapter compares the vector steps with the one-copy
environment's before it uses them.
"""

from __future__ import annotations

import importlib
import sys
from collections import OrderedDict
from collections.abc import Mapping
from typing import Any

import numpy as np

from abcrl.envs.arith import Formula
from abcrl.envs.gym_build import build, pinned_class

#: Built instances kept (one per recent batch of θ rows; a batch keeps its rows until
#: the engine compacts it).
CACHE = 8
#: Rows of the probe that measures the reset's draw (a count no state has as its size).
PROBE_ROWS = 97


class NotVectorisable(Exception):
    """The vector environment cannot step abcrl's rows (the message says why)."""


class _Draws:
    """Stands in for a vector environment's generator: ``uniform`` hands out the rows'
    own numbers, once; anything else it refuses.

    With ``u`` None (during steps) only empty draws are allowed: CartPole's autoreset
    draws the start states of the copies that ended, none here.
    """

    def __init__(self, u: np.ndarray | None = None, record: bool = False) -> None:
        self.u, self.record, self.sizes = u, record, []

    def uniform(self, low: Any = 0.0, high: Any = 1.0, size: Any = None) -> np.ndarray:
        shape = tuple(np.atleast_1d(size if size is not None else ()).tolist())
        if int(np.prod(shape)) == 0:
            return np.empty(shape)
        if self.record:
            self.sizes.append(shape)
            return np.random.default_rng(len(self.sizes)).uniform(low, high, shape)
        if self.u is None:
            raise NotVectorisable("it draws random numbers in step")
        u, self.u = self.u, None
        n, k = u.shape
        if shape == (k, n):
            return low + (high - low) * u.T
        if shape == (n, k):
            return low + (high - low) * u
        raise NotVectorisable(f"its reset draws {shape}, not ({k}, {n}) uniforms")

    def __getattr__(self, name: str) -> Any:
        raise NotVectorisable(f"its generator's {name!r} is used (abcrl offers 'uniform' alone)")


class VectorStepper:
    """Resets and steps batches of rows, each row in its own θ, through one vector class."""

    def __init__(
        self,
        cls: type,
        params: tuple[str, ...],
        kwargs: Mapping[str, Any],
        formulas: Mapping[str, tuple[str, Formula]],
        owner: str,
    ) -> None:
        self._pinned, self._params = pinned_class(cls), params
        self._kwargs, self._formulas, self._owner = dict(kwargs), dict(formulas), owner
        self._instances: OrderedDict[bytes, Any] = OrderedDict()
        self.name = f"{cls.__module__}:{cls.__qualname__}"
        self.reset_uniforms = 0

    def probe(self, theta_star: np.ndarray, dim: int) -> None:
        """Learn the reset's uniforms per row; raise NotVectorisable if the class does not fit."""
        theta = np.tile(theta_star, (PROBE_ROWS, 1))
        env = self._instance(theta)
        draws = _Draws(record=True)
        env.np_random = draws
        env.reset()
        sizes = draws.sizes
        if len(sizes) != 1 or len(sizes[0]) != 2 or PROBE_ROWS not in sizes[0]:
            raise NotVectorisable(
                f"its reset does not draw the copies' starts in one uniform call ({sizes})"
            )
        self.reset_uniforms = sizes[0][1 - sizes[0].index(PROBE_ROWS)]
        if self._state(env).shape != (PROBE_ROWS, dim):
            raise NotVectorisable(f"its state is {np.shape(env.state)}, not {dim} numbers per copy")

    def reset(self, theta: np.ndarray, u: np.ndarray) -> np.ndarray:
        env = self._instance(theta)
        env.np_random = _Draws(np.ascontiguousarray(u[:, : self.reset_uniforms]))
        env.reset()
        env.np_random = _Draws()
        return np.asfortranarray(self._state(env))

    def step(
        self, theta: np.ndarray, state: np.ndarray, action: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        env = self._instance(theta)
        env.state = np.array(state.T)  # CartPole's layout: (D, n)
        if hasattr(env, "prev_done"):  # no copy restarts: abcrl set its state
            env.prev_done = np.zeros(state.shape[0], dtype=bool)
        env.np_random = _Draws()
        _, reward, terminated, _, _ = env.step(np.asarray(action, dtype=np.int64))
        nxt = np.asfortranarray(self._state(env))
        return nxt, np.asarray(reward, dtype=np.float64), np.asarray(terminated, dtype=bool)

    def _state(self, env: Any) -> np.ndarray:
        return np.asarray(env.state, dtype=np.float64).T

    def _instance(self, theta: np.ndarray) -> Any:
        key = theta.tobytes() + bytes(str(theta.shape), "ascii")
        env = self._instances.get(key)
        if env is not None:
            self._instances.move_to_end(key)
            return env
        # Copies: a view of the caller's θ would change under a cached instance.
        pins = {p: np.array(theta[:, j]) for j, p in enumerate(self._params)}
        try:
            env = build(self._pinned, pins, {**self._kwargs, "num_envs": theta.shape[0]},
                        self._formulas, self._owner)  # fmt: skip
        except ValueError as exc:
            if "derive" in str(exc):
                raise
            raise NotVectorisable(f"its constructor fails on per-row θ ({exc})") from None
        except Exception as exc:  # a constructor that cannot take arrays for θ
            why = f"{type(exc).__name__}: {exc}"
            raise NotVectorisable(f"its constructor fails on per-row θ ({why})") from None
        self._instances[key] = env
        if len(self._instances) > CACHE:
            self._instances.popitem(last=False)
        return env


def open_stepper(
    spec: Any,
    params: tuple[str, ...],
    kwargs: Mapping[str, Any],
    formulas: Mapping[str, tuple[str, Formula]],
    owner: str,
) -> VectorStepper:
    """The vector stepper of gymnasium's ``spec``; NotVectorisable says why there is none."""
    entry = getattr(spec, "vector_entry_point", None)
    if entry is None:
        raise NotVectorisable("it has no vector entry point")
    if isinstance(entry, str):
        module, _, name = entry.partition(":")
        if not module.startswith("gymnasium.") and module not in sys.modules:
            # Nothing is imported that the allow-list did not: gymnasium's own modules,
            # or one the (allowed) module that registered the environment imported.
            raise NotVectorisable(f"its vector entry point's module {module} is not imported")
        try:
            cls = getattr(importlib.import_module(module), name)
        except Exception as exc:  # e.g. a JAX environment without jax
            raise NotVectorisable(f"its vector entry point {entry} does not load ({exc})") from None
    else:
        cls = entry
    if not isinstance(cls, type):
        raise NotVectorisable(f"its vector entry point {entry!r} is not a class")
    kwargs = dict(kwargs)
    if spec.max_episode_steps is not None:  # as gymnasium.make_vec passes it
        kwargs.setdefault("max_episode_steps", spec.max_episode_steps)
    return VectorStepper(cls, params, kwargs, formulas, owner)
