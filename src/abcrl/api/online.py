"""The online loop from Python: ``loop = abcrl.online("mountain-car", rounds=5, episodes=10)``.

Each round is a job on every episode so far (abcrl.online_loop): ``loop.step()`` runs
one and returns its record, ``loop.run()`` the rest. On a local cluster,
``cluster.online(...)`` runs each round's job on its workers, with the same
answers.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from abcrl.api.jobs import make_job
from abcrl.envs.base import Simulator
from abcrl.online_loop import OnlineLoop, OnlineSettings, Solver, solve_locally
from abcrl.policies import Policy
from abcrl.rollout import Episodes


class Online:
    """An online loop: ``step()``, ``run()``, ``rounds`` (one record per round done),
    ``policy`` (the last deployed policy, greedy), ``data`` (the log so far) and
    ``to_dict()`` (what ``abcrl online --json`` prints)."""

    def __init__(self, loop: OnlineLoop) -> None:
        self._loop = loop

    def step(self) -> dict[str, Any]:
        """One round: ABC on the log so far, plan, act, log; its record."""
        if self._loop.done:
            raise RuntimeError(f"the loop's {self._loop.online.rounds} rounds are done")
        return self._loop.step()

    def run(self) -> Online:
        """Every round left; the loop itself, for ``abcrl.online(...).run()``."""
        self._loop.run()
        return self

    @property
    def rounds(self) -> list[dict[str, Any]]:
        return list(self._loop.rounds)

    @property
    def policy(self) -> Policy | None:
        return self._loop.greedy

    @property
    def simulator(self) -> Simulator:
        return self._loop.sim

    @property
    def data(self) -> Episodes:
        return self._loop.data

    @property
    def done(self) -> bool:
        return self._loop.done

    def to_dict(self) -> dict[str, Any]:
        return self._loop.summary()

    def __repr__(self) -> str:
        loop = self._loop
        head = f"<Online {loop.sim.name} seed={loop.settings.seed}: "
        head += f"{len(loop.rounds)} of {loop.online.rounds} rounds"
        if not loop.rounds:
            return head + ">"
        last = loop.rounds[-1]
        names, mean = loop.sim.param_names, np.asarray(last["posterior"]["mean"])
        post = ", ".join(f"{n}={m:.4g}" for n, m in zip(names, mean, strict=True))
        return f"{head}; last value {last['value']:.4g} ({last['deployed']}); posterior {post}>"


def make_online(
    simulator: str | Path,
    fields: dict[str, Any],
    solver: Solver = solve_locally,
    caller: str = "abcrl.online",
) -> Online:
    """The loop of ``simulator`` with ``fields``: the loop's own (``rounds``, ``episodes``,
    ``explore``, ``deploy``, ``optimum``) and a job's (:func:`abcrl.solve`'s keywords)."""
    own = {k: fields.pop(k) for k in ("rounds", "episodes", "explore", "deploy", "optimum")
           if k in fields}  # fmt: skip
    missing = [k for k in ("rounds", "episodes") if k not in own]
    if missing:
        raise TypeError(f"abcrl.online needs {' and '.join(missing)} (rounds=R, episodes=M)")
    settings = OnlineSettings(**own)
    job = make_job(simulator, fields, caller)
    loop = OnlineLoop(job.sim, job.settings, settings, prior=job.prior, data=job.data,
                      solver=solver)  # fmt: skip
    return Online(loop)
