"""A local cluster: a router, samplers and planners as child processes.

Children are started with ``python -m abcrl …`` (a fresh interpreter: no fork
after a zenoh session exists), get SIGTERM if this process dies (Linux
PR_SET_PDEATHSIG), and are stopped with SIGTERM, then SIGKILL, on exit.
"""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import sys
import time
from contextlib import AbstractContextManager

from abcrl.limits import check_local_workers
from abcrl.net.session import ConnectError


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _die_with_parent() -> None:
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def spawn(args: list[str], *, verbose: bool = False, env: dict | None = None) -> subprocess.Popen:
    """``python -m abcrl ARGS`` as a child that dies with us, importing what we import.

    ``-P``: the child's working directory is not put first on its path, where a folder
    named ``abcrl`` (or a user's ``zenoh.py``) would shadow the installed package; our
    own first path entry (a script's folder, ``python -m``'s working directory, the
    console script's bin) goes on its ``PYTHONPATH`` instead, so a user's simulator
    module beside their script still loads in the workers.
    """
    child_env = dict(os.environ if env is None else env)
    child_env.setdefault("OPENBLAS_NUM_THREADS", "1")  # one process per core
    child_env.setdefault("OMP_NUM_THREADS", "1")
    first = os.path.abspath(sys.path[0] or os.curdir) if sys.path else None
    if first is not None and not sys.flags.safe_path:
        given = child_env.get("PYTHONPATH")
        child_env["PYTHONPATH"] = first + (os.pathsep + given if given else "")
    return subprocess.Popen(
        [sys.executable, "-P", "-m", "abcrl", *args],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=None if verbose else subprocess.DEVNULL,
        env=child_env,
        preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
    )


def wait_for_port(
    host: str, port: int, timeout: float, proc: subprocess.Popen | None = None
) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise ConnectError(
                f"the local router exited with code {proc.returncode} before listening on "
                f"{host}:{port} (--verbose shows its output)"
            )
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex((host, port)) == 0:
                return
        time.sleep(0.05)
    raise ConnectError(f"nothing listens on {host}:{port} after {timeout:.0f} s")


def stop_all(procs: list[subprocess.Popen], grace: float = 5.0) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace
    for p in procs:
        try:
            p.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


class LocalCluster(AbstractContextManager):
    """``with LocalCluster(2, 1) as endpoint:`` — a router and workers on loopback."""

    def __init__(
        self,
        samplers: int = 2,
        planners: int = 1,
        *,
        verbose: bool = False,
        name_prefix: str = "local",
        allow: list[str] | None = None,
    ) -> None:
        check_local_workers("samplers", samplers)  # before anything starts
        check_local_workers("planners", planners)
        self.n_samplers, self.n_planners, self.verbose = samplers, planners, verbose
        self.allow = [a for m in allow or [] for a in ("--allow", m)]
        self.prefix = name_prefix
        self.procs: list[subprocess.Popen] = []
        self.endpoint = ""

    def __enter__(self) -> str:
        port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{port}"
        try:
            router = spawn(["router", "--listen", self.endpoint], verbose=self.verbose)
            self.procs.append(router)
            wait_for_port("127.0.0.1", port, 15.0, router)
            tag = f"{self.prefix}-{os.getpid()}"
            for i in range(self.n_samplers):
                self.procs.append(
                    spawn(
                        [
                            *("sampler", "--connect", self.endpoint),
                            *("--name", f"{tag}-sampler-{i}", *self.allow),
                        ],
                        verbose=self.verbose,
                    )
                )
            for i in range(self.n_planners):
                self.procs.append(
                    spawn(
                        [
                            *("planner", "--connect", self.endpoint),
                            *("--name", f"{tag}-planner-{i}", *self.allow),
                        ],
                        verbose=self.verbose,
                    )
                )
        except BaseException:
            stop_all(self.procs)
            raise
        return self.endpoint

    def __exit__(self, *exc) -> None:
        stop_all(self.procs)
