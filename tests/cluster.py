"""Helpers for the integration tests: real routers and workers as OS processes on loopback."""

from __future__ import annotations

import copy
import functools
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

ABCRL = [sys.executable, "-m", "abcrl"]
SMALL = ["--nrol", "300", "--eval-episodes", "50"]
# A job that takes a few seconds on two samplers: 12 rounds of ε doubling, every
# ticket simulated to the end.
LONG_JOB = [
    "--env",
    "mountain-car",
    "--ndat",
    "10",
    "--statistic",
    "utility",
    "--epsilon",
    "0.00001",
    "--nsam",
    "500",
    "--no-early-rejection",
    *SMALL,
]

#: A plan of a few seconds (mountain car, 2000 rollouts): long enough to be caught mid-plan.
#: A job whose ABC is one round of 50 tickets (ε 3 accepts in it): its planning
#: (2000 rollouts) is what the tests using it are about, and ABC's nine ε doublings
#: at the default ε took minutes beside a busy machine.
PLAN_JOB = [
    "--env",
    "mountain-car",
    "--ndat",
    "5",
    "--nsam",
    "50",
    "--epsilon",
    "3",
    "--nrol",
    "2000",
    "--eval-episodes",
    "50",
    "--seed",
    "7",
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, timeout: float = 15.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise TimeoutError(f"port {port} never opened")


class Proc:
    """A child process whose stderr is collected line by line on a thread."""

    def __init__(self, args: list[str], log_dir: Path, label: str) -> None:
        self.label = label
        self.lines: list[str] = []
        self.log_path = log_dir / f"{label}.log"
        env = dict(
            os.environ,
            OPENBLAS_NUM_THREADS="1",
            OMP_NUM_THREADS="1",
            ABCRL_JOURNAL=str(log_dir / "journal.sqlite"),
        )
        self.p = subprocess.Popen(
            args,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.stdout = ""

    def _read(self) -> None:
        with self.log_path.open("w") as log:
            for line in self.p.stderr:
                self.lines.append(line)
                log.write(line)
                log.flush()

    def wait_for_line(self, text: str, timeout: float = 30.0, nth: int = 1) -> str:
        """The ``nth`` line holding ``text``, once printed."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            found = [line for line in list(self.lines) if text in line]
            if len(found) >= nth:
                return found[nth - 1]
            if self.p.poll() is not None and not self._reader.is_alive():
                break
            time.sleep(0.01)
        raise TimeoutError(f"{self.label} never printed {text!r}; its log: {self.log_path}")

    def job_id(self, timeout: float = 60.0) -> str:
        """The id an ``abcrl run`` prints when it starts journaling its job."""
        line = self.wait_for_line("journaled in", timeout=timeout)
        return re.search(r"job ((?:\S+~)?job-[0-9a-f]+) journaled", line).group(1)

    def finish(self, timeout: float = 120.0) -> int:
        """Its exit code once it ends; a process still running after ``timeout`` fails the test."""
        out: list[str] = []
        # stdout on a thread of its own (stderr belongs to the reader), so a hung
        # process cannot hold this call past its timeout.
        reader = threading.Thread(target=lambda: out.append(self.p.stdout.read()), daemon=True)
        reader.start()
        try:
            self.p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()
            raise AssertionError(
                f"{self.label} still running after {timeout:g} s; its log: {self.log_path}"
            ) from None
        reader.join(timeout=5)
        self._reader.join(timeout=5)
        self.stdout = out[0] if out else ""
        return self.p.returncode

    def json(self, timeout: float = 120.0) -> dict:
        rc = self.finish(timeout)
        assert rc == 0, f"{self.label} exited {rc}: {''.join(self.lines[-20:])}"
        return json.loads(self.stdout)

    def signal(self, sig: int) -> None:
        if self.p.poll() is None:
            self.p.send_signal(sig)

    def stop(self) -> None:
        self.signal(signal.SIGTERM)
        try:
            self.p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()


class Cluster:
    """A router and workers the test starts and stops itself."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.procs: list[Proc] = []
        self.router = self._start(["router", "--listen", self.endpoint], "router")
        wait_port(self.port)

    def _start(self, args: list[str], label: str) -> Proc:
        proc = Proc([*ABCRL, *args], self.log_dir, label)
        self.procs.append(proc)
        return proc

    def sampler(self, name: str, *extra: str) -> Proc:
        return self._worker("sampler", name, extra)

    def planner(self, name: str, *extra: str) -> Proc:
        return self._worker("planner", name, extra)

    def _worker(self, role: str, name: str, extra: tuple[str, ...]) -> Proc:
        proc = self._start([role, "--connect", self.endpoint, "--name", name, *extra], name)
        proc.wait_for_line("ready")
        return proc

    def run(self, args: list[str], label: str = "run") -> Proc:
        return self._start(["run", "--connect", self.endpoint, "--json", "--verbose", *args], label)

    def stop(self) -> None:
        for proc in reversed(self.procs):
            proc.stop()


def solve(args: list[str]) -> dict:
    """``abcrl solve --json`` of ``args``: the sequential answer a cluster must reproduce.

    Solved once per test session (a copy each call): ten tests compare with LONG_JOB's."""
    return copy.deepcopy(_solved(tuple(args)))


@functools.cache
def _solved(args: tuple[str, ...]) -> dict:
    out = subprocess.run(
        [*ABCRL, "solve", "--json", *args], capture_output=True, text=True, check=True, timeout=300
    )
    return json.loads(out.stdout)


def same_answer(a: dict, b: dict) -> None:
    assert a["accepted"] == b["accepted"]
    assert a["epsilon"] == b["epsilon"] and a["rounds"] == b["rounds"]
    assert a["policy"] == b["policy"]
    assert a["values"] == b["values"]
    assert a["diagnostics"] == b["diagnostics"]


def fill(disk: Path, leave: int) -> Path:
    """Take all but ``leave`` bytes of the file system at ``disk`` with one file."""
    st = os.statvfs(disk)
    filler = disk / "filler"
    with filler.open("wb") as f:
        f.write(b"\0" * (st.f_bavail * st.f_frsize - leave))
    return filler
