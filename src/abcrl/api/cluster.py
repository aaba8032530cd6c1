"""A local cluster from Python: ``with abcrl.LocalCluster(samplers=2) as c: c.run(...)``.

A zenoh router and sampler and planner processes on loopback, as ``abcrl run``
starts them, kept while the ``with`` block lasts; each ``run`` is one job on
them, the same answer :func:`abcrl.solve` gives.
"""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path
from typing import Any

from abcrl import envs
from abcrl.api.jobs import make_job
from abcrl.api.online import Online, make_online
from abcrl.api.results import Result, warn
from abcrl.checks import check_int
from abcrl.files.outdir import FinishedRun
from abcrl.net.session import client_config, open_session
from abcrl.services.coordinator.api import solve_on_cluster
from abcrl.services.coordinator.cluster import LocalCluster as _Processes


class LocalCluster(contextlib.AbstractContextManager):
    """``samplers`` and ``planners`` worker processes and a router on loopback.

    ``allow`` names the modules of your simulators and policies that the workers may
    import (``"gymnasium"``, ``"mysim"``); the built-ins need none.
    """

    def __init__(
        self,
        samplers: int = 2,
        planners: int = 1,
        *,
        allow: str | tuple[str, ...] | list[str] = (),
        verbose: bool = False,
    ) -> None:
        samplers = check_int("samplers", samplers, low=1)  # numpy's integers too; the limit
        planners = check_int("planners", planners, low=1)  # of workers a host is checked below
        allow = (allow,) if isinstance(allow, str) else allow
        if not isinstance(allow, list | tuple) or not all(isinstance(m, str) for m in allow):
            raise TypeError(f"allow must be a module name or a list of them, got {allow!r}")
        allow = tuple(allow)
        self._processes = _Processes(samplers, planners, verbose=verbose, allow=list(allow))
        self.allow = allow
        self._stack: contextlib.ExitStack | None = None
        self._session = None
        self.endpoint = ""

    def __enter__(self) -> LocalCluster:
        if self._stack is not None:
            raise RuntimeError("this LocalCluster is already running; make another")
        with contextlib.ExitStack() as stack:
            self.endpoint = stack.enter_context(self._processes)
            conf = client_config([self.endpoint], config_file=None, lease_ms=None)
            self._session = stack.enter_context(open_session(conf, self.endpoint))
            self._stack = stack.pop_all()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._stack is not None:
            self._stack.close()
        self._stack, self._session = None, None

    def run(self, simulator: str | Path, /, *, timeout: float = 60.0, **fields: Any) -> Result:
        """One job on the cluster (keywords as :func:`abcrl.solve`'s); the same answer."""
        if self._session is None:
            raise RuntimeError("use the cluster inside `with abcrl.LocalCluster(...) as c:`")
        job = make_job(simulator, fields, "LocalCluster.run")
        self._check_allowed(job.sim)
        kept: dict = {}
        result = solve_on_cluster(
            self._session, job.sim, job.settings, logging.getLogger("abcrl.api"),
            data=job.data, prior=job.prior, timeout=timeout,
            on_abc=lambda abc, planned: kept.update(abc=abc, planned=planned),
        )  # fmt: skip
        prior = job.prior or job.sim.default_prior()
        return warn(Result.of(FinishedRun(result, kept["abc"], kept["planned"], job.sim, prior)))

    def online(self, simulator: str | Path, /, *, timeout: float = 60.0, **fields: Any) -> Online:
        """An online loop whose rounds run on the cluster (keywords as :func:`abcrl.online`'s)."""
        if self._session is None:
            raise RuntimeError("use the cluster inside `with abcrl.LocalCluster(...) as c:`")
        session, log = self._session, logging.getLogger("abcrl.api")

        def solver(sim, settings, prior, data, r: int) -> dict:
            result = solve_on_cluster(session, sim, settings, log, data=data, prior=prior,
                                      timeout=timeout)  # fmt: skip
            for key in ("job", "workers", "dropped", "refused", "journal"):
                result.pop(key, None)  # the cluster's bookkeeping, not the round's answer
            return result

        loop = make_online(simulator, dict(fields), solver, "LocalCluster.online")
        self._check_allowed(loop.simulator)
        return loop

    def _check_allowed(self, sim: envs.Simulator) -> None:
        allowed = envs.Allow(self.allow)
        for need in envs.modules_needed(sim):
            if not allowed.permits(need):
                raise ValueError(
                    f"the cluster's workers do not allow {need!r}: "
                    f"start it with LocalCluster(..., allow=[{need!r}])"
                )
