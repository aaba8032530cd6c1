"""zenoh itself refuses a message larger than the protocol allows, on every role.

The codec's size check (abcrl.limits.MAX_MESSAGE_BYTES) runs on a message that
zenoh has already reassembled, and zenoh's default limit is 1 GiB: a 200 MB put
once took the router to 481 MiB. Here a router started the project's way and a
subscriber opened with the project's client config must both drop a 40 MB put.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import zenoh
from cluster import Cluster

from abcrl.limits import MAX_MESSAGE_BYTES, MAX_ZENOH_MESSAGE_BYTES
from abcrl.net.session import client_config, put, router_config

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
BIG = 40_000_000
KEY = "abcrl/v1/test/big"

# A plain subscriber with the client config every role uses: it prints the size of
# each message it gets, and its peak RSS (kB) when its stdin closes.
LISTENER = f"""
import sys, zenoh
from abcrl.net.session import client_config
def on(sample):
    print(len(sample.payload.to_bytes()), flush=True)
with zenoh.open(client_config([sys.argv[1]], lease_ms=None)) as s:
    sub = s.declare_subscriber({KEY!r}, on)
    print("ready", flush=True)
    sys.stdin.read()
hwm = [l.split()[1] for l in open("/proc/self/status") if l.startswith("VmHWM")][0]
print("hwm", hwm, flush=True)
"""


def peak_rss_kb(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return int(next(line.split()[1] for line in f if line.startswith("VmHWM")))


def test_every_roles_config_caps_zenohs_receive_size_at_the_protocols():
    assert MAX_MESSAGE_BYTES < MAX_ZENOH_MESSAGE_BYTES <= 2 * MAX_MESSAGE_BYTES
    limit = int(MAX_ZENOH_MESSAGE_BYTES)
    deployed = zenoh.Config.from_file(str(DEPLOY / "router.json5"))  # also read by zenohd
    for conf in (
        client_config(["tcp/127.0.0.1:1"]),
        router_config(["tcp/127.0.0.1:1"]),
        deployed,
    ):
        assert int(conf.get_json("transport/link/rx/max_message_size")) == limit


def test_a_stricter_limit_in_a_config_file_is_kept(tmp_path):
    path = tmp_path / "z.json5"
    path.write_text("{transport: {link: {rx: {max_message_size: 1000000}}}}")
    conf = client_config(["tcp/127.0.0.1:1"], config_file=str(path))
    assert int(conf.get_json("transport/link/rx/max_message_size")) == 1_000_000


def test_a_message_over_the_limit_never_reaches_a_subscriber(tmp_path):
    cluster = Cluster(tmp_path)
    listener = subprocess.Popen(
        [sys.executable, "-c", LISTENER, cluster.endpoint],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert listener.stdout.readline().strip() == "ready"
        router_before = peak_rss_kb(cluster.router.p.pid)
        with zenoh.open(client_config([cluster.endpoint], lease_ms=None)) as s:
            time.sleep(0.5)  # the subscription reaches the router
            put(s, KEY, b"\0" * 1000)
            put(s, KEY, b"\0" * BIG)
            put(s, KEY, b"\0" * 2000)  # the link still works after the refusal
            # Sent in order on one link: once 2000 arrives, 40 MB has come or never will.
            assert listener.stdout.readline().strip() == "1000"
            assert listener.stdout.readline().strip() == "2000"
        router_growth = peak_rss_kb(cluster.router.p.pid) - router_before
        listener.stdin.close()
        hwm = listener.stdout.readline().split()
        assert hwm[0] == "hwm", hwm
        # Holding the message takes 40 MB: unlimited, the router grew by 56 MB and the
        # listener peaked at 120 MB; capped, the router buffers at most the limit
        # (+17 MB) and the listener stays at 43 MB.
        assert router_growth < 30_000, router_growth
        assert int(hwm[1]) < 80_000, hwm
    finally:
        listener.kill()
        listener.wait()
        cluster.stop()
