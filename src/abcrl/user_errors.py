"""Errors of a user's code, a simulator's or a policy's, said in one line.

A simulator or a ``UserPolicy`` may raise, or return what the interface does
not allow, at a θ, state or step the checks before a job never met. Such an
error ends the job with one line naming what was being done, whose code failed
and where (``solve`` exits 2; a sampler or planner refuses the job), never a
traceback or a result of NaN.
"""

from __future__ import annotations

import contextlib
import traceback
from collections.abc import Iterator

from abcrl.envs.valid import InvalidTheta


class Abandoned(Exception):
    """Not the user's code failing: the caller left the work (a stop signal, a job gone,
    a plan nobody waits for), e.g. from an abcrl.rollout.pausing hook inside a
    simulation; :func:`simulator_errors` lets it through."""


class SimulatorError(ValueError):
    """The simulator (or a policy) failed during a job, at a θ the contract check's rows
    did not meet: the message is one line, naming the work, the error and where it was
    raised."""


class PolicyError(SimulatorError):
    """A user's policy raised, or returned actions that are not ``n`` integers in
    0 … n_actions − 1 (abcrl.policies.UserPolicy checks every ``act``)."""


def raised(exc: BaseException) -> str:
    """"KeyError: 'x' (at mysim.py:12)": an exception in one line, with where it was raised."""
    try:
        text = str(exc).splitlines()[0] if str(exc) else ""
    except Exception:  # an exception whose __str__ fails
        text = ""
    frames = traceback.extract_tb(exc.__traceback__)
    where = f" (at {frames[-1].filename}:{frames[-1].lineno})" if frames else ""
    return f"{type(exc).__name__}: {text[:300]}{where}"


@contextlib.contextmanager
def simulator_errors(what: str, owner: str) -> Iterator[None]:
    """Turn an error raised while simulating ``what`` into a SimulatorError, as a sampler
    refuses such a job; a policy's error says ``what`` too, and an invalid θ (the
    prior's fault) passes through as it is."""
    try:
        yield
    except PolicyError as exc:
        raise PolicyError(f"{what} failed: {exc}") from None
    except (InvalidTheta, SimulatorError, Abandoned):
        raise
    except (Exception, SystemExit, GeneratorExit) as exc:  # a user's simulator's code
        raise SimulatorError(f"{what} failed: {owner} raised {raised(exc)}") from None
