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
from pathlib import Path

from _common import header
from cluster import scaling

from abcrl.rejection import AbcSettings

SYNTHETIC = Path(__file__).with_name("synthetic_sampler.py")


def synthetic_sampler(endpoint: str, name: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, str(SYNTHETIC), "--connect", endpoint, "--name", name],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def capacity(n_samplers: int, block: int, n_sam: int, log: logging.Logger) -> dict:
    abc = AbcSettings(n_sam=n_sam, epsilon=1e-6)
    r = scaling(n_samplers, abc, log, start_sampler=synthetic_sampler, max_block=block)
    return {**r, "block": block, "coordinator": r["coordinator_cpu"], "router": r["router_cpu"]}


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
