"""How many tickets/s one coordinator and one router absorb, with samplers that cost nothing.

Synthetic samplers (``benchmarks/synthetic_sampler.py``: the real sampler with
its simulation replaced by a table lookup) answer leases as fast as the
messages go, so the rate is the coordinator's and the router's limit, not the
samplers'. This script is the coordinator (``ClusterJob``, as ``abcrl run``'s),
so its own CPU time is the coordinator's; the router's and the samplers' come
from /proc. The job is mountain car's (N_dat 10, ``utility``) with ε forced
through many levels (ε₀ 1e-6, every distance in [1, 2)). The lease size is
capped at ``--blocks`` values in turn (the ledger sizes leases at about 0.3 s
of a sampler's work, at most 2000 tickets: synthetic samplers always reach the
cap). All processes share this machine's 2 cores, so the figures are lower
bounds for a coordinator with a core of its own.

    python benchmarks/coordinator_capacity.py [--samplers 1 2 4] [--blocks 10 100 2000]
"""

from __future__ import annotations

import argparse
import logging
import subprocess
import sys
import time
from pathlib import Path

from _common import header
from cluster import _alive_samplers, cpu_seconds

from abcrl import envs
from abcrl.net.session import client_config, open_session
from abcrl.rejection import AbcSettings
from abcrl.sequential import SolveSettings, observe, ticket_job
from abcrl.services.coordinator.cluster import free_port, spawn, stop_all, wait_for_port
from abcrl.services.coordinator.job import ClusterJob

SYNTHETIC = Path(__file__).with_name("synthetic_sampler.py")


def capacity(n_samplers: int, block: int, n_sam: int, log: logging.Logger) -> dict:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = spawn(["router", "--listen", endpoint])
    procs = [router]
    try:
        wait_for_port("127.0.0.1", port, 15, router)
        samplers = [
            subprocess.Popen(
                [sys.executable, str(SYNTHETIC), "--connect", endpoint, "--name", f"syn-{i}"],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            for i in range(n_samplers)
        ]
        procs += samplers
        sim = envs.make("mountain-car")
        abc = AbcSettings(n_sam=n_sam, epsilon=1e-6)
        settings = SolveSettings(n_dat=10, seed=1, statistic="utility", abc=abc)
        job = ticket_job(sim, observe(sim, 10, 1, horizon=459, gamma=0.99), settings)
        with open_session(client_config([endpoint], lease_ms=None), endpoint) as session:
            cj = ClusterJob(session, job, abc, log)
            cj.ledger.max_block = block
            cj.ledger.first_block = min(cj.ledger.first_block, block)
            while _alive_samplers(session) < n_samplers:  # start the clock once all are up
                time.sleep(0.05)
            cpu0 = {p.pid: cpu_seconds(p.pid) for p in procs}
            me0, t0 = time.process_time(), time.perf_counter()
            res = cj.sample()
            wall = time.perf_counter() - t0
            me = time.process_time() - me0
            cpu = {p.pid: cpu_seconds(p.pid) - cpu0[p.pid] for p in procs}
            cj.close()
    finally:
        stop_all(procs)
    return {
        "samplers": n_samplers,
        "block": block,
        "tickets": res.tickets_simulated,
        "wall": wall,
        "rate": res.tickets_simulated / wall,
        "coordinator": me,
        "router": cpu[router.pid],
        "sampler_cpu": sum(cpu[p.pid] for p in samplers),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samplers", type=int, nargs="+", default=[1, 2, 4])
    p.add_argument("--blocks", type=int, nargs="+", default=[10, 100, 2000])
    p.add_argument("--nsam", type=int, default=20000)
    args = p.parse_args()
    header("coordinator capacity with synthetic samplers (no simulation)")
    log = logging.getLogger("bench")
    logging.basicConfig(level=logging.ERROR)
    print(
        f"{'samplers':>8s} {'lease ≤':>8s} {'tickets':>9s} {'wall s':>7s} {'tickets/s':>10s} "
        f"{'coord CPU s':>11s} {'router CPU s':>12s} {'samplers CPU s':>14s} "
        f"{'coord µs/ticket':>15s}"
    )
    best = 0.0
    for block in args.blocks:
        for n in args.samplers:
            r = capacity(n, block, args.nsam, log)
            best = max(best, r["rate"])
            print(
                f"{r['samplers']:8d} {r['block']:8d} {r['tickets']:9d} {r['wall']:7.2f} "
                f"{r['rate']:10.0f} {r['coordinator']:11.2f} {r['router']:12.2f} "
                f"{r['sampler_cpu']:14.2f} {1e6 * r['coordinator'] / r['tickets']:15.1f}",
                flush=True,
            )
    print(f"most tickets/s absorbed: {best:.0f} (target ≥ 50000)")


if __name__ == "__main__":
    main()
