"""Tickets: the unit of ABC work, and a pure function of (job, ticket).

Ticket k draws θ_k from the prior and simulates N_trj episodes of the logged
policy in μ_θk, all from the stream (seed, TICKET, k). :func:`compute_tickets`
does a whole range of tickets in one lockstep pass and returns the same numbers
whatever the split into blocks (DESIGN §2.1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from abcrl.envs.base import Simulator
from abcrl.policies import Policy
from abcrl.priors import Prior
from abcrl.rollout import simulate
from abcrl.seeding import Purpose, check_seed, stream
from abcrl.statistics import UtilityStatistic


@dataclass(frozen=True)
class TicketJob:
    """Everything a ticket's result depends on."""

    simulator: Simulator
    prior: Prior
    policy: Policy  # the logged policy, re-simulated in each sampled model
    data_utility: float  # Û_dat, mean utility of the observed episodes
    statistic: UtilityStatistic
    n_trj: int
    horizon: int
    gamma: float
    seed: int
    geometric: bool = False

    def __post_init__(self) -> None:
        check_seed(self.seed)
        if self.prior.dim != self.simulator.n_params:
            raise ValueError(
                f"the prior has {self.prior.dim} parameters, {self.simulator.name} needs "
                f"{self.simulator.n_params} ({', '.join(self.simulator.param_names)})"
            )
        if self.n_trj < 1 or self.horizon < 1:
            raise ValueError(f"n_trj and horizon must be ≥ 1, got {self.n_trj}, {self.horizon}")
        if not np.isfinite(self.data_utility):
            raise ValueError(f"the observed mean utility must be finite, got {self.data_utility}")


@dataclass
class TicketResults:
    ticket: np.ndarray  # (n,) int64
    theta: np.ndarray  # (n, P)
    utility: np.ndarray  # (n,) simulated mean utility Û_k
    distance: np.ndarray  # (n,) d_k

    def __len__(self) -> int:
        return int(self.ticket.size)

    @classmethod
    def concat(cls, parts: list[TicketResults]) -> TicketResults:
        return cls(
            np.concatenate([p.ticket for p in parts]),
            np.concatenate([p.theta for p in parts]),
            np.concatenate([p.utility for p in parts]),
            np.concatenate([p.distance for p in parts]),
        )


def compute_tickets(job: TicketJob, k0: int, k1: int) -> TicketResults:
    """Results of tickets ``k0 … k1 − 1``, simulated together."""
    if not 0 <= k0 < k1:
        raise ValueError(f"need 0 ≤ k0 < k1, got [{k0}, {k1})")
    sim = job.simulator
    tickets = np.arange(k0, k1, dtype=np.int64)
    streams = [stream(job.seed, Purpose.TICKET, int(k)) for k in tickets]
    theta = np.vstack([job.prior.sample(rng, 1) for rng in streams])
    rows = np.repeat(theta, job.n_trj, axis=0)
    episodes = simulate(
        sim,
        rows,
        job.policy,
        streams,
        horizon=job.horizon,
        gamma=job.gamma,
        geometric=job.geometric,
    )
    utility = episodes.utility.reshape(tickets.size, job.n_trj).mean(axis=1)
    return TicketResults(tickets, theta, utility, job.statistic.distance(job.data_utility, utility))
