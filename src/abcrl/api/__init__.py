"""abcrl from Python: ``abcrl.solve``, ``abcrl.load``, ``abcrl.LocalCluster`` (docs/python.md).

This layer sits on top of the others (it uses files, experiments, net and
services), beside the command line; ``import abcrl`` reaches it lazily, so
importing abcrl's core does not import the services.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from abcrl.api.cluster import LocalCluster
from abcrl.api.jobs import make_job
from abcrl.api.online import Online, make_online
from abcrl.api.results import Posterior, Result, load, warn
from abcrl.files.outdir import FinishedRun
from abcrl.sequential import solve as _solve


def solve(simulator: str | Path, /, **fields: Any) -> Result:
    """One ABC-LSPI job in this process, as ``abcrl solve`` runs it.

    ``simulator`` is a simulator's name (``"pendulum"``, ``"gymnasium:CartPole-v1"``,
    ``"mysim:MySim"``) or a job file (``"job.toml"``, whose fields the keywords
    override). Keywords are the job file's fields: ``n_dat``, ``seed``, ``data``
    (a log's path), ``statistic``, ``n_trj``, ``delta``, ``n_sam``, ``epsilon``,
    ``accept``, ``nearest``, ``n_rol``, ``eval_episodes``…, and the tables
    ``gymnasium={...}`` and ``prior={"m": {"dist": "uniform", "args": {...}}, …}``
    (or an ``abcrl.priors`` Prior). Bad values raise ValueError with the CLI's line.
    """
    job = make_job(simulator, fields)
    kept: dict = {}
    result = _solve(
        job.sim, job.settings, job.prior, data=job.data,
        on_abc=lambda abc, planned: kept.update(abc=abc, planned=planned),
    )  # fmt: skip
    prior = job.prior or job.sim.default_prior()
    return warn(Result.of(FinishedRun(result, kept["abc"], kept["planned"], job.sim, prior)))


def online(simulator: str | Path, /, **fields: Any) -> Online:
    """An online loop (``abcrl online``) in this process: ``rounds=R`` and ``episodes=M``,
    optionally ``explore``, ``deploy`` ("best" or "planned") and ``optimum``, and
    :func:`solve`'s keywords for every round's job. Nothing runs until ``step()`` or
    ``run()``."""
    return make_online(simulator, dict(fields))


__all__ = ["LocalCluster", "Online", "Posterior", "Result", "load", "online", "solve"]
