"""A gymnasium environment as a class of parametrised simulators.

``gymnasium:CartPole-v1`` with θ = some of the environment's constants (its
instance or class attributes, as in gymnasium's classic-control
environments). abcrl's interface is stateless and batched. Where the
environment has a vector entry point that steps as it does (CartPole's
``CartPoleVectorEnv``), a batch is stepped by one vector instance with θ one
value per row (abcrl.envs.gym_vector). Otherwise each row is stepped by an
environment instance made for its θ: its ``unwrapped.state`` is set to the
row's state, it steps, and the new ``unwrapped.state`` is read back; a row's
uniform seeds the instance's generator at reset. Termination maps onto a
terminal step; truncation is left to abcrl's own horizon.

**Derived constants follow θ.** An environment's constructor often derives
constants from others (CartPole: ``total_mass = masspole + masscart``,
``polemass_length = masspole * length``; MountainCar: its ``low``/``high``
arrays). Setting θ's attributes afterwards would leave those at the defaults,
so the dynamics would ignore θ or follow it wrongly. Instead, the instance for
a θ is built by running the environment class's own ``__init__`` with θ's
attributes *pinned*: every assignment to a pinned name keeps θ's value, so all
that ``__init__`` derives from them is derived from θ. Instances are cached
per θ (a ticket's rows share one).

**The state** is ``unwrapped.state``, not the observation (Acrobot's state is
its 4 angles and velocities, its observation 6 sines, cosines and
velocities). Where the job gives no bounds for a state component and the
observation space cannot give them (a different size, or infinite bounds),
they are measured: the range the state takes over random-policy episodes at
the environment's own constants, widened by a tenth on each side.

Row by row is a Python loop: CartPole runs at a few 10⁴ env-steps/s on one core
that way, and 25–55× that vectorised (``python benchmarks/gym_steps.py``).
"""

from __future__ import annotations

import importlib
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from abcrl.envs import arith, gym_vector
from abcrl.envs.base import Simulator
from abcrl.envs.gym_build import build, pinned_class

PREFIX = "gymnasium:"
#: Instances kept per simulator (one per recent θ).
CACHE = 256
#: Random-policy episodes and their longest length, for bounds the job does not give.
PROBE_EPISODES, PROBE_STEPS = 64, 500
#: Live fraction below which a vectorised batch is compacted (and a new vector instance
#: built, about 0.8 ms for CartPole): measured best for CartPole's random-policy episodes.
VECTOR_COMPACT_BELOW = 0.3


class GymSimulator(Simulator):
    reset_uniforms = 1
    step_uniforms = 0

    def __init__(
        self,
        env_id: str,
        params: Sequence[str],
        *,
        theta_star: Sequence[float] | None = None,
        low: Sequence[float] | None = None,
        high: Sequence[float] | None = None,
        reward_range: Sequence[float] | None = None,
        state_names: Sequence[str] | None = None,
        derive: Mapping[str, str] | None = None,
        vector: bool | None = None,
        module: str | None = None,
    ) -> None:
        try:
            import gymnasium
        except ImportError as exc:  # an optional extra: say how to get it, in one line
            raise ValueError(
                f"gymnasium:{env_id} needs gymnasium, which cannot be imported here ({exc}): "
                "pip install 'abcrl[gym]' (in a checkout: pip install -e '.[gym]')"
            ) from None
        self._module = module
        if module is not None:  # a user's module that registers the environment
            try:
                importlib.import_module(module)
            except Exception as exc:  # ImportError, or the module's own code failing
                raise ValueError(
                    f"gymnasium:{env_id}: cannot import module {module!r} (which should "
                    f"register it): {type(exc).__name__}: {exc}"
                ) from None

        self.env_id = env_id
        try:
            made = gymnasium.make(env_id)
        except Exception as exc:  # gymnasium's own errors (unknown id, deprecated…)
            why = f"{type(exc).__name__}: {exc}"
            raise ValueError(f"gymnasium cannot make {env_id!r}: {why}") from None
        self._env = made.unwrapped
        self._kwargs = dict(getattr(made.spec, "kwargs", None) or {})
        space = self._env.observation_space
        if not isinstance(self._env.action_space, gymnasium.spaces.Discrete):
            raise ValueError(
                f"{env_id}: abcrl needs a Discrete action space, got {self._env.action_space}"
            )
        if not isinstance(space, gymnasium.spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"{env_id}: abcrl needs a 1-D Box observation space, got {space}")
        twice = sorted({p for p in params if list(params).count(p) > 1})
        if twice:
            raise ValueError(f"{env_id}: params names {', '.join(map(repr, twice))} twice")
        for p in params:
            if not _is_number(getattr(self._env, p, None)):
                got = type(getattr(self._env, p)).__name__ if hasattr(self._env, p) else "none"
                raise ValueError(
                    f"{env_id}: {p!r} is not a numeric attribute of the environment (a "
                    f"number such as an int, a float or numpy.float32; got {got})"
                )
        self.name = PREFIX + env_id
        self.param_names = tuple(params)
        if theta_star is not None and len(theta_star) != len(params):
            raise ValueError(
                f"{env_id}: theta_star has {len(theta_star)} values for the {len(params)} "
                f"params ({', '.join(params)})"
            )
        self.theta_star = tuple(
            float(getattr(self._env, p)) for p in params
        ) if theta_star is None else tuple(float(x) for x in theta_star)  # fmt: skip
        self._derive = dict(derive or {})
        self._formulas: dict[str, tuple[str, arith.Formula]] = {}
        for target, text in self._derive.items():
            if target in self.param_names or not _is_number(getattr(self._env, target, None)):
                raise ValueError(
                    f"{env_id}: derive {target!r}: must name a numeric attribute of the "
                    f"environment that is not in θ ({', '.join(self.param_names)})"
                )
            owner = f"{env_id}: derive {target}"
            self._formulas[target] = (text, arith.parse(text, self.param_names, owner))
        self.n_actions = int(self._env.action_space.n)
        #: abcrl's action a is the environment's start + a (Discrete(3, start=-1): −1, 0, 1)
        self._action_start = int(self._env.action_space.start)
        self.reward_range = tuple(reward_range) if reward_range is not None else (-1.0, 1.0)
        self._pinned_class = pinned_class(type(self._env))
        self._instances: OrderedDict[tuple[float, ...], Any] = OrderedDict()
        dim = self._state_dim()
        self._low, self._high = self._bounds(dim, space, low, high)
        if state_names is not None and len(state_names) != dim:
            raise ValueError(
                f"{env_id}: state_names has {len(state_names)} names for a {dim}-component "
                "state (unwrapped.state)"
            )
        self.state_names = tuple(state_names or (f"s{i}" for i in range(dim)))
        if vector is not None and not isinstance(vector, bool):
            raise ValueError(f"{env_id}: vector = {vector!r}: must be true or false")
        self._vector: gym_vector.VectorStepper | None = None
        self.stepping = "row by row: vector = false in the job"
        if vector is not False:
            try:
                self._vector = self._open_vector(made.spec, dim)
                self.stepping = f"vectorised: {self._vector.name}"
            except gym_vector.NotVectorisable as exc:
                if vector:
                    raise ValueError(
                        f"{env_id}: vector = true, but its vector environment cannot step "
                        f"abcrl's rows: {exc}"
                    ) from None
                self.stepping = f"row by row: {exc}"
        self.reset_uniforms = self._vector.reset_uniforms if self._vector else 1
        if self._vector is not None:  # each batch builds an instance: compact less often
            self.compact_below = VECTOR_COMPACT_BELOW

    def config(self) -> dict[str, Any]:
        """What another process needs to build the same simulator (plain data).

        The bounds are written out even when measured, so every worker uses the same.
        """
        return {
            "params": list(self.param_names),
            "theta_star": list(self.theta_star),
            "low": self._low.tolist(),
            "high": self._high.tolist(),
            "reward_range": list(self.reward_range),
            "state_names": list(self.state_names),
            **({"derive": dict(self._derive)} if self._derive else {}),
            "vector": self._vector is not None,
            **({"module": self._module} if self._module is not None else {}),
        }

    def derived(self) -> dict[str, list[str]]:
        """Per θ name, the other attributes the constructor derives from it (for docs, checks)."""
        star = np.asarray(self.theta_star, dtype=np.float64)
        base = _numbers(self._build(star))
        out = {}
        for j, p in enumerate(self.param_names):
            row = star.copy()
            row[j] = row[j] * 1.5 + 1.0
            moved = _numbers(self._build(row))
            out[p] = sorted(
                k for k in base if k not in self.param_names and base[k] != moved.get(k)
            )
        return out

    def state_bounds(self, theta):
        shape = (*np.shape(theta)[:-1], self._low.size)
        return np.broadcast_to(self._low, shape).copy(), np.broadcast_to(self._high, shape).copy()

    def _instance(self, row: np.ndarray) -> Any:
        """The environment built for θ = ``row`` by its own ``__init__``, θ pinned."""
        key = tuple(float(v) for v in row)
        env = self._instances.get(key)
        if env is not None:
            self._instances.move_to_end(key)
            return env
        env = self._instances[key] = self._build(row)
        if len(self._instances) > CACHE:
            self._instances.popitem(last=False)
        return env

    def _build(self, row: np.ndarray) -> Any:
        pins = dict(zip(self.param_names, (float(v) for v in row), strict=True))
        return build(self._pinned_class, pins, self._kwargs, self._formulas, self.env_id)

    def _open_vector(self, spec: Any, dim: int) -> gym_vector.VectorStepper:
        """The environment's vector stepper, once its steps are seen to be the one-copy
        environment's; NotVectorisable says why not."""
        stepper = gym_vector.open_stepper(
            spec, self.param_names, self._kwargs, self._formulas, self.env_id
        )
        star = self.theta_star_array()
        stepper.probe(star, dim)
        rng = np.random.default_rng(0)
        theta = star * rng.uniform(0.75, 1.25, (gym_vector.PROBE_ROWS, star.size))
        state = stepper.reset(theta, rng.random((theta.shape[0], stepper.reset_uniforms)))
        for _ in range(PROBE_STEPS // 10):
            action = rng.integers(self.n_actions, size=theta.shape[0])
            with np.errstate(all="ignore"):  # a θ* whose states blow up: compared as is
                got = self._step_vector(stepper, theta, state, action)
                want = self._step_rows(theta, state, action)
            same = (
                np.isclose(got[0], want[0], rtol=1e-9, atol=1e-12, equal_nan=True).all(axis=1)
                & np.isclose(got[1], want[1], rtol=1e-6, atol=1e-12)
                & (got[2] == want[2])
            )
            if not same.all():
                i = int(np.flatnonzero(~same)[0])
                raise gym_vector.NotVectorisable(
                    f"its step at θ = {theta[i].tolist()} from {state[i].tolist()} gives "
                    f"{got[0][i].tolist()}, reward {got[1][i]}, terminal {bool(got[2][i])}; "
                    f"the environment itself gives {want[0][i].tolist()}, reward "
                    f"{want[1][i]}, terminal {bool(want[2][i])}"
                )
            state = want[0]
        return stepper

    def _state_dim(self) -> int:
        env = self._instance(np.asarray(self.theta_star, dtype=np.float64))
        env.reset(seed=0)
        state = np.asarray(getattr(env, "state", None), dtype=np.float64)
        if state.ndim != 1 or state.size == 0:
            raise ValueError(
                f"{self.env_id}: abcrl needs unwrapped.state as a 1-D array of numbers after "
                f"reset, got {getattr(env, 'state', None)!r}"
            )
        return state.size

    def _bounds(self, dim: int, space: Any, low: Any, high: Any) -> tuple[np.ndarray, np.ndarray]:
        """The job's bounds, else the observation's where it is the state, else measured."""
        given = [np.asarray(b, dtype=np.float64) if b is not None else None for b in (low, high)]
        for name, b in zip(("low", "high"), given, strict=True):
            if b is not None and b.shape != (dim,):
                raise ValueError(
                    f"{self.env_id}: {name} has {b.size} entries for a {dim}-component state "
                    "(unwrapped.state)"
                )
        if given[0] is not None and given[1] is not None and not np.all(given[0] < given[1]):
            i = int(np.flatnonzero(~(given[0] < given[1]))[0])
            raise ValueError(
                f"{self.env_id}: low must be below high in every component; component {i}: "
                f"low {float(given[0][i])!r}, high {float(given[1][i])!r}"
            )
        # The observation's bounds are the state's only when it is the state's size.
        observed = (space.low, space.high) if space.shape == (dim,) else (-np.inf, np.inf)
        lo, hi = (
            b if b is not None else np.broadcast_to(np.asarray(o, np.float64), (dim,))
            for b, o in zip(given, observed, strict=True)
        )
        unknown = ~(np.isfinite(lo) & np.isfinite(hi))
        if unknown.any():
            m_lo, m_hi = self._measured_bounds(dim)
            lo, hi = np.where(unknown, m_lo, lo), np.where(unknown, m_hi, hi)
        return lo.astype(np.float64), hi.astype(np.float64)

    def _measured_bounds(self, dim: int) -> tuple[np.ndarray, np.ndarray]:
        theta = np.asarray(self.theta_star, dtype=np.float64)
        env, rng = self._instance(theta), np.random.default_rng(0)
        seen = []
        for episode in range(PROBE_EPISODES):
            env.reset(seed=episode)
            for _ in range(PROBE_STEPS):
                seen.append(np.asarray(env.state, dtype=np.float64))
                _, _, term, _, _ = env.step(int(rng.integers(self.n_actions)) + self._action_start)
                if term:
                    break
            seen.append(np.asarray(env.state, dtype=np.float64))
        seen = np.asarray(seen)
        seen = seen[np.all(np.isfinite(seen), axis=1)]
        if seen.shape[0] == 0:
            raise ValueError(f"{self.env_id}: its state is never finite; give low and high")
        lo, hi = seen.min(axis=0), seen.max(axis=0)
        pad = np.where(hi > lo, 0.1 * (hi - lo), 1.0)
        return lo - pad, hi + pad

    def reset(self, theta, u):
        if self._vector is not None:
            return self._vector.reset(theta, u)
        out = np.empty((theta.shape[0], self._low.size), order="F")
        for i in range(theta.shape[0]):
            env = self._instance(theta[i])
            env.reset(seed=int(u[i, 0] * 2**31))
            out[i] = np.asarray(env.state, dtype=np.float64)
        return out

    def step(self, theta, state, action, u):
        if self._vector is None:
            return self._step_rows(theta, state, action)
        return self._step_vector(self._vector, theta, state, action)

    def _step_vector(self, stepper: gym_vector.VectorStepper, theta, state, action):
        """The batch through the vector environment, non-finite rows kept as
        :meth:`_step_rows` keeps them."""
        nxt, reward, terminal = stepper.step(theta, state, action + self._action_start)
        done = ~np.all(np.isfinite(state), axis=1)  # finished rows the engine still steps
        if done.any():
            nxt[done], reward[done], terminal[done] = state[done], 0.0, True
        return nxt, reward, terminal

    def _step_rows(self, theta, state, action):
        """One environment instance per row (its θ's), stepped row by row."""
        n = theta.shape[0]
        nxt = np.empty((n, self._low.size), order="F")
        reward, terminal = np.empty(n), np.zeros(n, dtype=bool)
        for i in range(n):
            if not np.all(np.isfinite(state[i])):  # a finished row the engine still steps
                nxt[i], reward[i], terminal[i] = state[i], 0.0, True
                continue
            env = self._instance(theta[i])
            env.state = np.array(state[i])
            if hasattr(env, "steps_beyond_terminated"):  # classic control: a fresh row
                env.steps_beyond_terminated = None
            _, r, term, _, _ = env.step(int(action[i]) + self._action_start)
            nxt[i] = np.asarray(env.state, dtype=np.float64)
            reward[i] = r  # a NaN stays NaN: the contract and the tickets' check refuse it
            terminal[i] = term
        return nxt, reward, terminal


def _is_number(v: Any) -> bool:
    """A number θ may set: Python's or numpy's (an environment keeping np.float32), not a bool."""
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(
        v, (bool, np.bool_)
    )


def _numbers(env: Any) -> dict[str, Any]:
    """The instance's numeric attributes (arrays as tuples), to see what θ moved."""
    out = {}
    for k, v in vars(env).items():
        if k.startswith("_"):
            continue
        if _is_number(v):
            out[k] = float(v)
        elif isinstance(v, np.ndarray) and v.dtype.kind == "f" and k != "state":
            out[k] = tuple(v.ravel().tolist())
    return out
