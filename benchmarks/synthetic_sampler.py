"""A sampler that answers leases from precomputed results: no simulation at all.

The real sampler (abcrl.services.sampler.worker.Sampler: its queries, leases,
result messages, fairness and liveliness) with its ticket computation replaced
by a table lookup, so the coordinator and the router are the only things that
take time. Every ticket's θ is θ* (a valid draw) and its distance is drawn from
U(1, 2) once, so a job with a tiny ε runs through many ε levels. Started by
``benchmarks/coordinator_capacity.py``:

    python benchmarks/synthetic_sampler.py --connect tcp/127.0.0.1:7447 --name syn-0
"""

from __future__ import annotations

import argparse

import numpy as np

from abcrl.services.common import serve
from abcrl.services.sampler import worker
from abcrl.tickets import TicketJob, TicketResults

#: Precomputed distances and utilities, reused cyclically.
TABLE = 1 << 16
_rng = np.random.default_rng(0)
_DISTANCE = 1.0 + _rng.random(TABLE)
_UTILITY = -50.0 + _rng.random(TABLE)


def from_table(job: TicketJob, k0: int, k1: int, **_: object) -> TicketResults:
    """The lease's results, looked up (what compute_in_passes would return, shape for shape)."""
    ticket = np.arange(k0, k1, dtype=np.int64)
    theta = np.tile(job.simulator.theta_star_array(), (ticket.size, 1))
    at = ticket % TABLE
    return TicketResults(ticket, theta, _UTILITY[at], _DISTANCE[at])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--connect", required=True)
    p.add_argument("--name", required=True)
    args = p.parse_args()
    worker.compute_in_passes = from_table
    serve("sampler", worker.Sampler, connect=[args.connect], name=args.name)


if __name__ == "__main__":
    main()
