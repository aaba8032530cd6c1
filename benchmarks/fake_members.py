"""A job beside many fake sampler tokens that beat but never work: how much slower is it?

One router, two real samplers and one planner as child processes; one child
"crowd" process declares N liveliness tokens ``alive/sampler/fake-i`` and puts
a heartbeat for each every 0.25 s (as real samplers do); this script runs the
same ``abcrl run --connect`` job without and with the crowd and prints both
wall times, their ratio and what the coordinator dropped. Equal work: same
job, same seed, same workers; the answer must be identical.

    python benchmarks/fake_members.py [--fakes 2000]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

from _common import header

from abcrl.services.coordinator.cluster import free_port, spawn, stop_all, wait_for_port

JOB = ["--env", "mountain-car", "--ndat", "10", "--statistic", "utility", "--epsilon", "0.00001"]
JOB += ["--nsam", "500", "--no-early-rejection", "--nrol", "300", "--eval-episodes", "50"]

CROWD = r"""
import sys, time, zenoh
from abcrl.net import keys
from abcrl.net.messages import encode
from abcrl.net.session import client_config, put
endpoint, n = sys.argv[1], int(sys.argv[2])
with zenoh.open(client_config([endpoint], lease_ms=None)) as s:
    names = [f"fake-{i}" for i in range(n)]
    tokens = [s.liveliness().declare_token(keys.alive("sampler", x)) for x in names]
    print("ready", flush=True)
    seq = 0
    while True:
        t0 = time.monotonic()
        for x in names:
            put(s, keys.heartbeat("sampler", x), encode("heartbeat", {"worker": x, "seq": seq}))
        seq += 1
        time.sleep(max(0.0, 0.25 - (time.monotonic() - t0)))
"""


def run_job(endpoint: str) -> tuple[float, dict]:
    t0 = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-m", "abcrl", "run", "--connect", endpoint, "--json", "--no-journal",
         "--timeout", "600", *JOB],
        capture_output=True, text=True, check=True, timeout=1800,
    )  # fmt: skip
    return time.perf_counter() - t0, json.loads(out.stdout)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fakes", type=int, default=2000)
    args = p.parse_args()
    header(f"a job beside {args.fakes} fake sampler tokens with heartbeats")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    procs = [spawn(["router", "--listen", endpoint])]
    try:
        wait_for_port("127.0.0.1", port, 15.0, procs[0])
        for i in range(2):
            procs.append(spawn(["sampler", "--connect", endpoint, "--name", f"s-{i}"]))
        procs.append(spawn(["planner", "--connect", endpoint, "--name", "p"]))
        time.sleep(3.0)
        alone, base = run_job(endpoint)
        crowd = subprocess.Popen(
            [sys.executable, "-c", CROWD, endpoint, str(args.fakes)],
            stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        procs.append(crowd)
        assert crowd.stdout.readline().strip() == "ready"
        time.sleep(2.0)
        crowded, res = run_job(endpoint)
    finally:
        stop_all(procs)
    same = res["accepted"] == base["accepted"] and res["values"] == base["values"]
    print(f"without fakes: {alone:7.2f} s   dropped {base['dropped']}")
    print(f"with {args.fakes} fakes: {crowded:7.2f} s   dropped {res['dropped']}")
    print(f"ratio (with / without): {crowded / alone:.2f}   same answer: {same}")


if __name__ == "__main__":
    main()
