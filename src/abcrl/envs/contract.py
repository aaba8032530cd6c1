"""The simulator contract, checked on a few rows before a job does any work.

A simulator that breaks the interface (abcrl.envs.base) does not fail where
it breaks: a state of the wrong shape fails deep in the rollout engine, a NaN
reward surfaces as "the observed mean utility must be finite", a reward
outside ``reward_range`` silently voids early rejection's bound, and a θ
component the dynamics never read returns its prior as a "posterior". So
before a job, :func:`check` calls the simulator on a few rows and refuses it
with one line naming the method and the offending value:

================  ==============================================================
shape and dtype   ``reset`` gives ``(n, D)`` numbers, D = ``len(state_names)``;
                  ``step`` gives ``(n, D)``, ``(n,)`` rewards, ``(n,)`` terminals
finite            start states, next states and rewards of finite inputs
reward range      every reward inside ``reward_range``
determinism       the same θ, states, actions and uniforms give the same outputs
sensitivity       each θ component changes some start state, next state, reward
                  or terminal somewhere in its prior (a constant that changes
                  nothing cannot be inferred)
================  ==============================================================

``abcrl envs --check SIMULATOR [JOB.toml]`` runs it and prints what it tried.
"""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from abcrl.envs.base import Simulator
from abcrl.envs.valid import InvalidTheta
from abcrl.priors import Prior
from abcrl.user_errors import raised

#: Rows per check, steps per episode checked, and θ values tried per component.
ROWS, STEPS, VALUES = 16, 20, 5
#: The longest one call on the check's few rows may take: a simulator that waits on
#: something forever is said so, not waited on (main thread only, where a timer can stop it).
CALL_SECONDS = 60.0


class ContractError(ValueError):
    """The simulator breaks its interface; the message is one line."""


@dataclass
class Checked:
    """What :func:`check` tried, for ``abcrl envs --check``."""

    rows: int
    steps: int
    values: dict[str, list[float]] = field(default_factory=dict)

    def lines(self, sim: Simulator) -> list[str]:
        out = [
            f"{sim.name}: the contract holds on {self.rows} prior draws × {self.steps} steps "
            "(shapes, dtypes, finite outputs, rewards in "
            f"[{sim.reward_range[0]:g}, {sim.reward_range[1]:g}], determinism)"
        ]
        for name, values in self.values.items():
            tried = ", ".join(f"{v:.4g}" for v in values)
            out.append(f"  {name}: changes the dynamics (tried {tried})")
        return out


def check(
    sim: Simulator, prior: Prior | None = None, *, rows: int = ROWS, seed: int = 0
) -> Checked:
    """Raise ContractError on the first breach; return what was checked.

    The rows are the prior's draws (default: the simulator's default prior) from a
    generator seeded by ``seed``: the check is the same every time.
    """
    declarations(sim)
    prior = prior or sim.default_prior()
    rng = np.random.default_rng(seed)
    theta = np.asfortranarray(prior.sample(rng, rows))
    _bounds(sim, theta)
    try:
        sim.check_theta(theta)
    except InvalidTheta as exc:  # the prior's fault, not the simulator's: said as such
        raise InvalidTheta(f"the prior drew an invalid model: {exc}") from None
    _episodes(sim, theta, rng)
    done = Checked(rows, STEPS)
    draws = prior.sample(np.random.default_rng(1), 1000)  # each component's values, and base
    for j, name in enumerate(sim.param_names):
        done.values[name] = _sensitive(sim, draws, j, name, rng)
    return done


def declarations(sim: Simulator) -> None:
    """The class attributes the interface needs, consistent with each other."""
    owner = type(sim).__name__
    if not sim.param_names:
        raise ContractError(f"{owner}.param_names is empty: θ needs at least one parameter")
    if len(sim.theta_star) != len(sim.param_names):
        raise ContractError(
            f"{owner}.theta_star has {len(sim.theta_star)} values for the "
            f"{len(sim.param_names)} param_names ({', '.join(sim.param_names)})"
        )
    if not all(_real(v) for v in sim.theta_star):
        raise ContractError(f"{owner}.theta_star is {sim.theta_star!r}; expected finite numbers")
    if not sim.state_names:
        raise ContractError(f"{owner}.state_names is empty: a state needs at least one number")
    n = sim.n_actions
    if not (isinstance(n, (int, np.integer)) and not isinstance(n, bool) and n >= 1):
        raise ContractError(f"{owner}.n_actions is {n!r}; expected an integer ≥ 1")
    rr = sim.reward_range
    ok = isinstance(rr, (tuple, list)) and len(rr) == 2 and all(_real(x) for x in rr)
    if not (ok and rr[0] < rr[1]):
        raise ContractError(
            f"{owner}.reward_range is {sim.reward_range!r}; expected (r_min, r_max), finite, "
            "with r_min < r_max"
        )


def _real(x: Any) -> bool:
    """A finite real number (not a bool, not a string)."""
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool) and (
        bool(np.isfinite(x))
    )


def _call(sim: Simulator, method: str, *args: np.ndarray) -> Any:
    """The simulator's method on copies of ``args``; it must leave them as they were (the
    engine passes its own arrays, and a row's next step reads them)."""
    fn: Callable = getattr(sim, method)
    copies = [np.array(a, order="F") for a in args]
    try:
        with _time_limit(f"{sim.name}.{method}", args[0].shape[0]):
            out = fn(*copies)
    except ContractError:
        raise
    except (Exception, SystemExit, GeneratorExit) as exc:  # a user's code: the simulator's
        raise ContractError(f"{sim.name}.{method} raised {raised(exc)}") from None
    names = ("θ", "states", "actions", "uniforms") if method == "step" else ("θ", "uniforms")
    for name, a, c in zip(names, args, copies, strict=False):
        if not np.array_equal(a, c, equal_nan=True):
            raise ContractError(
                f"{sim.name}.{method} changed its {name} argument; it must leave its inputs "
                "as they are (copy before changing them)"
            )
    return out


@contextlib.contextmanager
def _time_limit(what: str, rows: int) -> Iterator[None]:
    """ContractError if the block outlasts CALL_SECONDS (a SIGALRM timer; off the main
    thread, or where there is no such signal, no limit)."""
    usable = hasattr(signal, "setitimer") and threading.current_thread() is threading.main_thread()
    if not usable:
        yield
        return

    def expired(signum, frame):
        raise ContractError(
            f"{what} did not return within {CALL_SECONDS:g} s on {rows} rows: a simulator "
            "must return (is it waiting for something?)"
        )

    previous = signal.signal(signal.SIGALRM, expired)
    started = time.monotonic()
    delay, interval = signal.setitimer(signal.ITIMER_REAL, CALL_SECONDS)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
        if delay > 0:  # someone else's timer (pytest-timeout's, say): give back what is left
            left = max(delay - (time.monotonic() - started), 1e-3)
            signal.setitimer(signal.ITIMER_REAL, left, interval)


def _array(
    sim: Simulator, method: str, what: str, value: Any, shape: tuple[int, ...]
) -> np.ndarray:
    a = np.asarray(value)
    if a.shape != shape:
        raise ContractError(
            f"{sim.name}.{method} returned {what} of shape {a.shape}; expected {shape} "
            f"({shape[0]} rows" + (f", {shape[1]} = len(state_names))" if len(shape) > 1 else ")")
        )
    if what == "terminals":
        if a.dtype.kind not in "bui" or (a.dtype.kind != "b" and not np.isin(a, (0, 1)).all()):
            raise ContractError(
                f"{sim.name}.{method} returned terminals of dtype {a.dtype}; expected booleans"
            )
        return a.astype(bool)
    if a.dtype.kind not in "fiu":
        raise ContractError(
            f"{sim.name}.{method} returned {what} of dtype {a.dtype}; expected numbers (float64)"
        )
    a = a.astype(np.float64)
    bad = ~np.isfinite(a)
    if bad.any():
        row = int(np.flatnonzero(bad.reshape(a.shape[0], -1).any(axis=1))[0])
        raise ContractError(
            f"{sim.name}.{method} returned non-finite {what} {np.atleast_1d(a[row]).tolist()} "
            f"(row {row}) from finite inputs"
        )
    return a


def _bounds(sim: Simulator, theta: np.ndarray) -> None:
    """state_bounds gives two (n, D) arrays of numbers (the box is checked by check_theta)."""
    out = _call(sim, "state_bounds", theta)
    if not isinstance(out, tuple) or len(out) != 2:
        raise ContractError(
            f"{sim.name}.state_bounds returned {type(out).__name__}; expected a tuple (low, high)"
        )
    for what, b in zip(("low bounds", "high bounds"), out, strict=True):
        a = np.asarray(b)
        if a.shape != (theta.shape[0], sim.state_dim) or a.dtype.kind not in "fiu":
            raise ContractError(
                f"{sim.name}.state_bounds returned {what} of shape {a.shape} and dtype "
                f"{a.dtype}; expected numbers of shape ({theta.shape[0]}, {sim.state_dim}), "
                f"{sim.state_dim} = len(state_names) (are state_names the state's?)"
            )


def _reset(sim: Simulator, theta: np.ndarray, u: np.ndarray) -> np.ndarray:
    n, d = theta.shape[0], sim.state_dim
    first = _array(sim, "reset", "start states", _call(sim, "reset", theta, u), (n, d))
    again = _array(sim, "reset", "start states", _call(sim, "reset", theta, u), (n, d))
    if not np.array_equal(first, again):
        raise ContractError(
            f"{sim.name}.reset is not deterministic: the same θ and uniforms gave "
            f"{_first_difference(first, again)}; draw randomness only from the uniforms u"
        )
    return first


def _step(sim: Simulator, theta, state, action, u) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n, d = theta.shape[0], sim.state_dim
    outs = []
    for _ in range(2):
        out = _call(sim, "step", theta, state, action, u)
        if not isinstance(out, tuple) or len(out) != 3:
            raise ContractError(
                f"{sim.name}.step returned {type(out).__name__}; expected a tuple "
                "(next states, rewards, terminals)"
            )
        nxt = _array(sim, "step", "next states", out[0], (n, d))
        reward = _array(sim, "step", "rewards", out[1], (n,))
        terminal = _array(sim, "step", "terminals", out[2], (n,))
        outs.append((nxt, reward, terminal))
    (a, b) = outs
    if not all(np.array_equal(x, y) for x, y in zip(a, b, strict=True)):
        raise ContractError(
            f"{sim.name}.step is not deterministic: the same θ, states, actions and uniforms "
            "gave different outputs; draw randomness only from the uniforms u"
        )
    lo, hi = sim.reward_range
    tol = 1e-9 * max(1.0, abs(lo), abs(hi))
    out_of_range = (a[1] < lo - tol) | (a[1] > hi + tol)
    if out_of_range.any():
        i = int(np.flatnonzero(out_of_range)[0])
        raise ContractError(
            f"{sim.name}.step returned reward {a[1][i]:g} (row {i}) outside reward_range "
            f"[{lo:g}, {hi:g}]; the utility range and early rejection rely on it: widen it"
        )
    return a


def _episodes(sim: Simulator, theta: np.ndarray, rng: np.random.Generator) -> None:
    """Every contract item but sensitivity, along STEPS steps of random actions."""
    n = theta.shape[0]
    state = _reset(sim, theta, rng.random((n, sim.reset_uniforms)))
    live = np.arange(n)
    for _ in range(STEPS):
        if live.size == 0:
            return
        action = rng.integers(sim.n_actions, size=live.size)
        u = rng.random((live.size, sim.step_uniforms))
        nxt, _, terminal = _step(sim, theta[live], state[live], action, u)
        state[live] = nxt
        live = live[~terminal]


def _sensitive(
    sim: Simulator, draws: np.ndarray, j: int, name: str, rng: np.random.Generator
) -> list[float]:
    """The values of θ_j tried (quantiles of the prior's ``draws``); ContractError if none
    changed anything.

    The other components stay at the prior's median; states are spread over the state
    box and every action is taken from each, with the same uniforms for every value.
    """
    base = np.median(draws, axis=0)
    values = np.unique(np.quantile(draws[:, j], np.linspace(0.02, 0.98, VALUES)))
    thetas = np.repeat(base[None, :], values.size, axis=0)
    thetas[:, j] = values
    ok = _valid_rows(sim, thetas)
    values, thetas = values[ok], thetas[ok]
    low, high = sim.state_bounds(base[None, :])
    m, a = ROWS * 4, sim.n_actions
    states = np.repeat(low + (high - low) * rng.random((m, low.shape[-1])), a, axis=0)
    actions = np.tile(np.arange(a), m)
    u_reset = rng.random((m * a, sim.reset_uniforms))
    u_step = rng.random((m * a, sim.step_uniforms))
    seen = None
    for t in thetas:
        rows = np.repeat(t[None, :], m * a, axis=0)
        outs = (_reset(sim, rows, u_reset), *_step(sim, rows, states, actions, u_step))
        if seen is None:
            seen = outs
        elif not all(np.array_equal(x, y) for x, y in zip(seen, outs, strict=True)):
            return values.tolist()
    others = ", ".join(
        f"{n}={v:.4g}" for k, (n, v) in enumerate(zip(sim.param_names, base, strict=True)) if k != j
    )
    tried = ", ".join(f"{v:.4g}" for v in values)
    raise ContractError(
        f"{sim.name}: θ component {name!r} changes nothing: reset and step gave the same "
        f"states, rewards and terminals for {name} = {tried}"
        + (f" (others at {others})" if others else "")
        + f" from {m} states × {a} actions; a constant the dynamics never read cannot be "
        "inferred: remove it from θ"
    )


def _valid_rows(sim: Simulator, thetas: np.ndarray) -> np.ndarray:
    ok = np.ones(thetas.shape[0], dtype=bool)
    for i in range(thetas.shape[0]):
        try:
            sim.check_theta(thetas[i])
        except ValueError:
            ok[i] = False
    return ok


def _first_difference(a: np.ndarray, b: np.ndarray) -> str:
    i = int(np.flatnonzero(~np.all(a == b, axis=tuple(range(1, a.ndim))))[0])
    return f"{a[i].tolist()} and then {b[i].tolist()} (row {i})"
