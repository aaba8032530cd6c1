"""Tickets: the unit of ABC work, and a pure function of (job, ticket).

Ticket k draws θ_k from the prior and simulates N_trj episodes of the logged
policy in μ_θk, all from the stream (seed, TICKET, k). :func:`compute_tickets`
does a whole range of tickets in one lockstep pass and returns the same numbers
whatever the split into blocks (docs/algorithm.md#tickets).

Early rejection: ticket k is judged against its round's threshold
ε_r = ε₀·2^r, r = k // N_sam, only. Once the reward range proves that d_k ≥ ε_r
whatever the remaining steps bring, the ticket is stopped and reported with
the proven lower bound as its distance (``complete`` False). The accepted
ticket is never stopped, so ABC's answer does not change; rejected tickets of
mountain car need about a third of their steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from abcrl.checks import check_int, check_real
from abcrl.envs.base import Simulator
from abcrl.limits import MAX_TICKET_STEPS, check_simulated_work
from abcrl.policies import Policy
from abcrl.priors import Prior
from abcrl.rollout import StopGroups, simulate
from abcrl.seeding import Purpose, check_seed, stream
from abcrl.statistics import FeatureSummary, UtilityStatistic, mean_summaries


def round_epsilon(epsilon0: float, r):
    """ε of round r: ε₀ doubled r times (r may be an array of rounds).

    ldexp, not ε₀ · 2.0**r: the same exact doubling, but 2.0**r alone overflows
    for r ≥ 1024 even when ε₀ is tiny enough for the product to be finite.
    """
    if np.ndim(r) == 0:
        return math.ldexp(epsilon0, int(r))
    return np.ldexp(epsilon0, np.asarray(r, dtype=np.int64))


@dataclass(frozen=True)
class EarlyRejection:
    """The thresholds tickets are judged against: ABC's ε₀ and N_sam.

    See docs/algorithm.md#early-rejection.
    """

    epsilon0: float
    n_sam: int

    def __post_init__(self) -> None:
        check_real("epsilon0", self.epsilon0, low=0, low_open=True)
        check_int("n_sam", self.n_sam, low=1)

    def threshold(self, tickets: np.ndarray) -> np.ndarray:
        return round_epsilon(self.epsilon0, np.asarray(tickets) // self.n_sam)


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
    early_rejection: EarlyRejection | None = None
    #: The ``features`` statistic's observed summary and weights (docs/algorithm.md#features).
    features: FeatureSummary | None = None

    def __post_init__(self) -> None:
        check_seed(self.seed)
        if (self.statistic.name == "features") != (self.features is not None):
            raise ValueError("the features statistic needs a feature summary, and only it")
        if self.features is not None and (self.geometric or self.early_rejection is not None):
            raise ValueError(
                "the features statistic goes with the discounted episode model and without "
                "early rejection (its bounds cover the utility alone)"
            )
        if self.features is not None and self.features.basis.dim != self.simulator.state_dim:
            raise ValueError(
                f"the feature basis has {self.features.basis.dim} state dimensions, "
                f"{self.simulator.name} has {self.simulator.state_dim}"
            )
        if self.prior.dim != self.simulator.n_params:
            raise ValueError(
                f"the prior has {self.prior.dim} parameters, {self.simulator.name} needs "
                f"{self.simulator.n_params} ({', '.join(self.simulator.param_names)})"
            )
        if self.n_trj < 1 or self.horizon < 1:
            raise ValueError(f"n_trj and horizon must be ≥ 1, got {self.n_trj}, {self.horizon}")
        if not np.isfinite(self.data_utility):
            raise ValueError(f"the observed mean utility must be finite, got {self.data_utility}")
        check_model_work(self.simulator, self.prior, self.n_trj, self.horizon)


def prior_step_cost(sim: Simulator, prior: Prior) -> float:
    """The most one step can cost anywhere in the prior's support, substeps included."""
    low, high = (np.asarray(b, dtype=np.float64) for b in prior.support())
    return sim.step_cost(low, high)


def check_model_work(sim: Simulator, prior: Prior, n_trj: int, horizon: int) -> None:
    """Refuse, before any work, a prior that can draw an invalid model (InvalidTheta) or
    tickets whose simulated steps, substeps included, exceed MAX_TICKET_STEPS (ValueError)."""
    sim.check_prior(prior)
    check_simulated_work("N_trj", n_trj, horizon, prior_step_cost(sim, prior), MAX_TICKET_STEPS)


@dataclass
class TicketResults:
    ticket: np.ndarray  # (n,) int64
    theta: np.ndarray  # (n, P)
    utility: np.ndarray  # (n,) simulated mean utility Û_k
    distance: np.ndarray  # (n,) d_k
    #: (n,) bool: False for a ticket stopped early, whose distance is then a
    #: proven lower bound (≥ its round's ε) and utility the bound's end nearest Û_dat.
    complete: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.complete is None:
            self.complete = np.ones(self.ticket.size, dtype=bool)

    def __len__(self) -> int:
        return int(self.ticket.size)

    def take(self, index: np.ndarray) -> TicketResults:
        return TicketResults(
            self.ticket[index],
            self.theta[index],
            self.utility[index],
            self.distance[index],
            self.complete[index],
        )

    @classmethod
    def concat(cls, parts: list[TicketResults]) -> TicketResults:
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in _RESULT_FIELDS))


_RESULT_FIELDS = ("ticket", "theta", "utility", "distance", "complete")


def compute_tickets(job: TicketJob, k0: int, k1: int) -> TicketResults:
    """Results of tickets ``k0 … k1 − 1``, simulated together."""
    if not 0 <= k0 < k1:
        raise ValueError(f"need 0 ≤ k0 < k1, got [{k0}, {k1})")
    sim = job.simulator
    tickets = np.arange(k0, k1, dtype=np.int64)
    streams = [stream(job.seed, Purpose.TICKET, int(k)) for k in tickets]
    theta = np.vstack([job.prior.sample(rng, 1) for rng in streams])
    sim.check_theta(theta)  # e.g. a prior whose draws overflow to inf
    rows = np.repeat(theta, job.n_trj, axis=0)
    stop = None
    if job.early_rejection is not None:
        stop = _certainly_rejected(job, job.early_rejection.threshold(tickets))
    episodes = simulate(
        sim,
        rows,
        job.policy,
        streams,
        horizon=job.horizon,
        gamma=job.gamma,
        geometric=job.geometric,
        stop_groups=stop,
        features=job.features.basis.features if job.features is not None else None,
    )
    utility = episodes.utility.reshape(tickets.size, job.n_trj).mean(axis=1)
    if job.features is not None:
        means = mean_summaries(episodes.utility, episodes.feature_sums, tickets.size)
        return TicketResults(tickets, theta, utility, job.features.distance(means))
    complete = np.ones(tickets.size, dtype=bool)
    if episodes.stopped is not None:
        complete = np.isnan(episodes.stopped[:, 0])
        lo, hi = episodes.stopped[~complete].T
        utility[~complete] = np.clip(job.data_utility, lo, hi)  # nearest Û_dat in [lo, hi]
    distance = job.statistic.distance(job.data_utility, utility)
    return TicketResults(tickets, theta, utility, distance, complete)


def _certainly_rejected(job: TicketJob, threshold: np.ndarray) -> StopGroups:
    """Groups whose distance is ≥ their threshold for any Û_k in [lo, hi].

    The margin covers the rounding between these partial sums and the final
    mean; it is far below any ε a user would set.
    """
    u_dat = job.data_utility
    margin = 1e-9 * max(1.0, abs(u_dat), job.statistic.u_range)

    def stop(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        nearest = np.clip(u_dat, lo, hi)
        return job.statistic.distance(u_dat, nearest) >= threshold + margin

    return stop
