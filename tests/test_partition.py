"""A multi-host partition, with hosts as network namespaces joined by veth links.

router ── veth ── sampler s-1        (10.77.1.0/24)
       ── veth ── sampler s-2        (10.77.2.0/24)
       ── veth ── coordinator + planner (10.77.3.0/24)

Mid-job, s-1's link is cut (no RST, no FIN: its TCP connection just goes
quiet, as when a cable is pulled), then restored. Needs root and ``ip netns``;
skipped, saying why, where either is missing.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import time
import uuid

import pytest
from cluster import ABCRL, LONG_JOB, Proc, same_answer, solve

PORT = 7447


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=10)


def _why_not() -> str | None:
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"abcrl-probe-{uuid.uuid4().hex[:6]}"
    try:
        _ip("netns", "add", probe)
    except subprocess.CalledProcessError as exc:
        return f"`ip netns add` is not permitted here: {exc.stderr.strip()}"
    _ip("netns", "del", probe)
    return None


class Hosts:
    """Namespaces ``router``, ``s1`` … ``sN``, ``coord``; each non-router one on its own link."""

    def __init__(self, samplers: int = 2) -> None:
        tag = uuid.uuid4().hex[:5]
        self.linked = (*(f"s{i}" for i in range(1, samplers + 1)), "coord")
        self.ns = {h: f"abcrl-{tag}-{h}" for h in ("router", *self.linked)}
        self.link = {}  # host → the router-side veth name
        for name in self.ns.values():
            _ip("netns", "add", name)
            _ip("-n", name, "link", "set", "lo", "up")
        for i, host in enumerate(self.linked, start=1):
            outer, inner = f"r{tag}{i}", f"h{tag}{i}"
            _ip("link", "add", outer, "type", "veth", "peer", "name", inner)
            _ip("link", "set", outer, "netns", self.ns["router"])
            _ip("link", "set", inner, "netns", self.ns[host])
            _ip("-n", self.ns["router"], "addr", "add", f"10.77.{i}.1/24", "dev", outer)
            _ip("-n", self.ns[host], "addr", "add", f"10.77.{i}.2/24", "dev", inner)
            _ip("-n", self.ns["router"], "link", "set", outer, "up")
            _ip("-n", self.ns[host], "link", "set", inner, "up")
            self.link[host] = outer

    def router_endpoint(self, host: str) -> str:
        i = self.linked.index(host) + 1
        return f"tcp/10.77.{i}.1:{PORT}"

    def cmd(self, host: str, args: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns[host], *ABCRL, *args]

    def cut(self, host: str, up: bool = False) -> None:
        _ip("-n", self.ns["router"], "link", "set", self.link[host], "up" if up else "down")

    def remove(self) -> None:
        for name in self.ns.values():
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=10)


def starter(hosts: Hosts, tmp_path, procs: list[Proc]):
    """``start(host, args, label)``: an abcrl process in ``host``'s namespace, kept in ``procs``."""

    def start(host: str, args: list[str], label: str) -> Proc:
        procs.append(Proc(hosts.cmd(host, args), tmp_path, label))
        return procs[-1]

    return start


@pytest.fixture
def hosts(request):
    reason = _why_not()
    if reason is not None:
        print(f"partition test skipped: {reason}")
        pytest.skip(reason)
    h = Hosts(getattr(request, "param", 2))
    yield h
    h.remove()


@pytest.mark.parametrize("hosts", [4], indirect=True)
def test_four_samplers_on_four_hosts_give_solves_answer(hosts, tmp_path):
    """Each sampler in a network namespace of its own, reaching the router over its own
    link, as on separate hosts: the answer is solve's, every ticket counted once."""
    procs: list[Proc] = []
    start = starter(hosts, tmp_path, procs)

    try:
        router = start("router", ["router", "--listen", f"tcp/0.0.0.0:{PORT}"], "router")
        router.wait_for_line("router listening", timeout=30)
        for i in range(1, 5):
            args = ["sampler", "--connect", hosts.router_endpoint(f"s{i}"), "--name", f"s-{i}"]
            start(f"s{i}", args, f"s{i}")
        start("coord", ["planner", "--connect", hosts.router_endpoint("coord"), "--name", "p"], "p")
        run = start("coord", ["run", "--connect", hosts.router_endpoint("coord"), "--json",
                              *LONG_JOB], "run")  # fmt: skip
        result = run.json(timeout=180)
        same_answer(result, solve(LONG_JOB))
        assert sum(w["tickets"] for w in result["workers"].values()) == result["tickets_simulated"]
        assert {f"s-{i}" for i in range(1, 5)} <= set(result["workers"])
    finally:
        for proc in reversed(procs):
            proc.stop()


def test_a_cut_sampler_link_is_survived_and_its_work_redone_once(hosts, tmp_path):
    procs: list[Proc] = []
    start = starter(hosts, tmp_path, procs)

    try:
        router = start("router", ["router", "--listen", f"tcp/0.0.0.0:{PORT}"], "router")
        router.wait_for_line("router listening", timeout=30)
        s1 = start(
            "s1", ["sampler", "--connect", hosts.router_endpoint("s1"), "--name", "s-1"], "s1"
        )
        start("s2", ["sampler", "--connect", hosts.router_endpoint("s2"), "--name", "s-2"], "s2")
        start("coord", ["planner", "--connect", hosts.router_endpoint("coord"), "--name", "p"], "p")
        run = start(
            "coord",
            ["run", "--connect", hosts.router_endpoint("coord"), "--json", "--verbose", *LONG_JOB],
            "run",
        )
        s1.wait_for_line("job job-", timeout=60)
        time.sleep(1.0)
        hosts.cut("s1")
        # The heartbeat first. Whether s-1 held a lease at the cut depends on timing (it
        # may be between two); that a held block is handed back is test_reliability's.
        run.wait_for_line("sampler s-1 silent", timeout=10)
        run.wait_for_line("sampler s-1 gone", timeout=15)  # then the transport lease
        time.sleep(1.0)
        hosts.cut("s1", up=True)
        result = run.json(timeout=180)
        same_answer(result, solve(LONG_JOB))
        # Every ticket counted once: the workers' fresh tickets add up to the total.
        assert sum(w["tickets"] for w in result["workers"].values()) == result["tickets_simulated"]
        # Both did work; which did more depends on the host's load (s-1 resumes after the
        # cut), so that is not asserted.
        assert result["workers"]["s-1"]["tickets"] > 0
        assert result["workers"]["s-2"]["tickets"] > 0
        assert s1.p.poll() is None  # the cut sampler survived the partition
    finally:
        for proc in reversed(procs):
            proc.stop()
