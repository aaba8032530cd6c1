"""Tickets: the unit of ABC work, and a pure function of (job, ticket).

Ticket k draws θ_k from the prior and simulates N_trj episodes in μ_θk under
the logged policies, in the logged proportions (each policy's share of the N_trj
is fixed by the job), all from the stream (seed, TICKET, k). Its distance
compares each logged policy's simulated episodes with its observed ones. :func:`compute_tickets`
does a whole range of tickets in one lockstep pass and returns the same numbers
whatever the split into blocks (docs/algorithm.md#tickets).

Early rejection: ticket k is judged against its round's threshold
ε_r = ε₀·2^r, r = k // N_sam, only. Once the reward range proves that d_k ≥ ε_r
whatever the remaining steps bring (one logged policy's mismatch is enough), the
ticket is stopped and reported with the proven lower bound as its distance
(``complete`` False). The accepted ticket is never stopped, so ABC's answer
does not change; rejected tickets of mountain car need about a third of their
steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from abcrl.checks import check_choice, check_int, check_real
from abcrl.envs.base import Simulator
from abcrl.kernels.engine import ENGINES, simulate_on
from abcrl.kernels.engine import unsupported as fast_unsupported
from abcrl.kernels.stream_heads import box_heads
from abcrl.limits import (
    MAX_LOGGED_POLICIES,
    MAX_LOGGED_VALUES,
    MAX_TICKET_STEPS,
    check_simulated_work,
)
from abcrl.plain import count_values
from abcrl.policies import Policy
from abcrl.policy_mix import PolicyMix
from abcrl.priors import BoxUniform, Prior
from abcrl.proposal import Proposal
from abcrl.rollout import StopGroups, StopSummaries
from abcrl.seeding import Purpose, check_seed, stream
from abcrl.statistics import (
    SUMMARY_STATISTICS,
    FeatureSummary,
    UtilityStatistic,
    episode_summaries,
    mean_summaries,
)
from abcrl.user_errors import SimulatorError, simulator_errors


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
class LoggedPolicy:
    """One policy of the log: what it is, its episodes' count and mean utility Û_dat,i,
    and how many of each ticket's N_trj simulated episodes follow it."""

    policy: Policy
    n_dat: int
    data_utility: float
    n_trj: int

    def __post_init__(self) -> None:
        check_int("logged episodes", self.n_dat, low=1)
        check_int("simulated episodes", self.n_trj, low=1)
        if not np.isfinite(self.data_utility):
            raise ValueError(f"the observed mean utility must be finite, got {self.data_utility}")


def simulated_mix(logged: tuple[LoggedPolicy, ...]) -> PolicyMix:
    """The logged policies as a ticket (or the features pilot) simulates them."""
    return PolicyMix(tuple(lp.policy for lp in logged), tuple(lp.n_trj for lp in logged))


def split_episodes(n_trj: int, counts: tuple[int, ...]) -> tuple[int, ...]:
    """N_trj shared out in proportion to ``counts`` (largest remainders, ties to the
    earlier policy), at least one each: how many simulated episodes each logged policy gets."""
    p, total = len(counts), sum(counts)
    if not 1 <= p <= n_trj:
        raise ValueError(
            f"N_trj = {n_trj} cannot give each of the {p} logged policies a simulated "
            f"episode; raise --ntrj to at least {p}"
        )
    share = [n_trj * c // total for c in counts]
    left = n_trj - sum(share)
    for i in sorted(range(p), key=lambda i: (-(n_trj * counts[i] % total), i))[:left]:
        share[i] += 1
    while 0 in share:  # a rare policy still gets one, taken from the largest share
        share[share.index(max(share))] -= 1
        share[share.index(0)] = 1
    return tuple(share)


@dataclass(frozen=True)
class TicketJob:
    """Everything a ticket's result depends on."""

    simulator: Simulator
    prior: Prior
    #: The logged policies, each re-simulated in every sampled model and compared with
    #: its own episodes; their ``n_trj`` add up to N_trj.
    logged: tuple[LoggedPolicy, ...]
    statistic: UtilityStatistic
    n_trj: int
    horizon: int
    gamma: float
    seed: int
    geometric: bool = False
    early_rejection: EarlyRejection | None = None
    #: The ``features`` statistic's observed summary and weights (docs/algorithm.md#features).
    features: FeatureSummary | None = None
    #: ABC-SMC's generation g ≥ 1: θ from its proposal instead of the prior (abcrl.smc).
    proposal: Proposal | None = None
    #: Which engine simulates the episodes (abcrl.kernels.engine.ENGINES): a part of the
    #: job, since the fast one draws other random numbers than the reference.
    engine: str = "reference"

    def __post_init__(self) -> None:
        check_seed(self.seed)
        check_choice("engine", self.engine, ENGINES)
        object.__setattr__(self, "logged", tuple(self.logged))
        if not 1 <= len(self.logged) <= MAX_LOGGED_POLICIES:
            raise ValueError(
                f"a job needs 1 … {MAX_LOGGED_POLICIES} logged policies, got {len(self.logged)}"
            )
        if sum(lp.n_trj for lp in self.logged) != self.n_trj:
            raise ValueError(
                f"the logged policies' simulated episodes add up to "
                f"{sum(lp.n_trj for lp in self.logged)}, not N_trj = {self.n_trj}"
            )
        for i, lp in enumerate(self.logged):
            if lp.policy.n_actions != self.simulator.n_actions:
                raise ValueError(
                    f"logged policy {i} has {lp.policy.n_actions} actions, "
                    f"{self.simulator.name} has {self.simulator.n_actions}"
                )
        if self.features is not None and self.features.n_policies != len(self.logged):
            raise ValueError(
                f"the feature summary covers {self.features.n_policies} policies, "
                f"the job logs {len(self.logged)}"
            )
        if (self.statistic.name in SUMMARY_STATISTICS) != (self.features is not None):
            raise ValueError("the features and ends statistics need a feature summary; none other")
        if self.features is not None and self.features.ends != (self.statistic.name == "ends"):
            raise ValueError("the ends statistic's summary has the ends coordinates, and only it")
        if self.features is not None and self.geometric:
            raise ValueError("the features statistic goes with the discounted episode model")
        if self.features is not None and self.early_rejection is not None and self.features.ends:
            raise ValueError(
                "early rejection with a feature summary needs the features statistic (its bounds "
                "do not cover the ends coordinates)"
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
        values = sum(count_values(lp.policy.to_dict()) for lp in self.logged)
        if values > MAX_LOGGED_VALUES:
            raise ValueError(
                f"the logged policies hold {values:,} values (Q tables, weights); a job "
                f"carries at most {MAX_LOGGED_VALUES:,}: log fewer or smaller policies "
                "(a grid policy holds actions × cells^D)"
            )
        if self.proposal is not None:
            if self.proposal.theta.shape[1] != self.prior.dim:
                raise ValueError(
                    f"the proposal's θ has {self.proposal.theta.shape[1]} entries, the prior "
                    f"{self.prior.dim}"
                )
            outside = ~np.isfinite(self.prior.log_density(self.proposal.theta))
            if outside.any():  # its draws must be the prior's models, with their costs
                i = int(np.flatnonzero(outside)[0])
                raise ValueError(
                    f"the proposal's θ {self.proposal.theta[i].tolist()} is outside the prior's "
                    "support"
                )
        if self.n_trj < 1 or self.horizon < 1:
            raise ValueError(f"n_trj and horizon must be ≥ 1, got {self.n_trj}, {self.horizon}")
        check_model_work(self.simulator, self.prior, self.n_trj, self.horizon)
        if self.engine == "fast":
            why = fast_unsupported(self.simulator, self.policies, geometric=self.geometric)
            if why is not None:
                raise ValueError(f"{why}; use engine 'reference'")

    @property
    def policies(self) -> PolicyMix:
        """The logged policies as one ticket simulates them: N_trj rows, split in order."""
        return simulated_mix(self.logged)

    @property
    def data_means(self) -> np.ndarray:
        """Û_dat,i per logged policy."""
        return np.array([lp.data_utility for lp in self.logged])

    @property
    def data_utility(self) -> float:
        """Û_dat, the mean utility of all observed episodes (for reports)."""
        n = np.array([lp.n_dat for lp in self.logged], dtype=np.float64)
        return float(np.dot(n, self.data_means) / n.sum())

    @property
    def bounds(self) -> np.ndarray:
        """The statistic's bound term per logged policy (0 but for ``hoeffding``)."""
        return np.array([self.statistic.bound(lp.n_dat, lp.n_trj) for lp in self.logged])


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


class NonFiniteTickets(SimulatorError):
    """Tickets whose distance or utility is not finite: the simulator returned NaN or inf
    (the contract check before a job sees only a few rows). The same rule in ``solve``
    and on every sampler, so the one and the other refuse the same job."""


def compute_checked(job: TicketJob, k0: int, k1: int) -> TicketResults:
    """:func:`compute_tickets`, with the simulator's errors and non-finite results refused."""
    with simulator_errors(f"tickets [{k0}, {k1})", job.simulator.name):
        res = compute_tickets(job, k0, k1)
    check_finite(res, k0, k1, job.simulator.name)
    return res


def check_finite(res: TicketResults, k0: int, k1: int, owner: str) -> None:
    """Raise NonFiniteTickets naming the first such ticket and its θ."""
    bad = ~(np.isfinite(res.distance) & np.isfinite(res.utility))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        theta = ", ".join(f"{v:.6g}" for v in res.theta[i])
        raise NonFiniteTickets(
            f"tickets [{k0}, {k1}) gave non-finite distances: ticket {int(res.ticket[i])} "
            f"(θ = {theta}) has utility {res.utility[i]:g} and distance {res.distance[i]:g}; "
            f"{owner} returned non-finite rewards or states there"
        )


#: From this many tickets on, a fast-engine block with a box prior draws its tickets'
#: θ and keys in bulk (abcrl.kernels.stream_heads: the same numbers, ~0.5 ms a block
#: instead of ~45 µs a ticket); smaller blocks build each ticket's generator.
BULK_HEADS_FROM = 16


def compute_tickets(job: TicketJob, k0: int, k1: int) -> TicketResults:
    """Results of tickets ``k0 … k1 − 1``, simulated together."""
    if not 0 <= k0 < k1:
        raise ValueError(f"need 0 ≤ k0 < k1, got [{k0}, {k1})")
    tickets = np.arange(k0, k1, dtype=np.int64)
    proposal = job.proposal
    bulk = job.engine == "fast" and type(job.prior) is BoxUniform
    if proposal is None and bulk and tickets.size >= BULK_HEADS_FROM:
        # the streams' first numbers without the streams
        theta, keys = box_heads(job.seed, Purpose.TICKET, tickets, job.prior.low, job.prior.high)
        return results_at(job, tickets, theta, keys=keys)
    if proposal is None:
        streams = [stream(job.seed, Purpose.TICKET, int(k)) for k in tickets]
        theta = np.vstack([job.prior.sample(rng, 1) for rng in streams])
    else:  # ABC-SMC: the generation's own streams, θ from its proposal
        streams = [stream(job.seed, Purpose.TICKET, proposal.stream_key(k)) for k in tickets]
        theta = np.vstack([proposal.draw(rng, job.prior) for rng in streams])
    return results_at(job, tickets, theta, streams)


def results_at(
    job: TicketJob,
    tickets: np.ndarray,
    theta: np.ndarray,
    streams: list[np.random.Generator] | None = None,
    *,
    keys: np.ndarray | None = None,
) -> TicketResults:
    """The results of models ``theta`` ``(n, P)``, each simulating its episodes from the
    generator beside it after its θ was drawn (or, on the fast engine, from its ticket
    key, that generator's next draw): :func:`compute_tickets`' work once θ is known (an
    outside sampler's model function can call it too)."""
    sim = job.simulator
    sim.check_theta(theta)  # e.g. a prior whose draws overflow to inf
    rows = np.repeat(theta, job.n_trj, axis=0)
    stop = stop_summaries = None
    if job.early_rejection is not None:
        threshold = job.early_rejection.threshold(tickets)
        if job.features is None:
            stop = _certainly_rejected(job, threshold)
        else:
            stop_summaries = _certainly_far(job, threshold)
    mix = job.policies
    episodes = simulate_on(
        job.engine,
        sim,
        rows,
        mix,
        streams,
        keys=keys,
        horizon=job.horizon,
        gamma=job.gamma,
        geometric=job.geometric,
        stop_groups=stop,
        stop_summaries=stop_summaries,
        features=job.features.basis if job.features is not None else None,
        ends=job.features is not None and job.features.ends,
        feature_stride=job.features.stride if job.features is not None else 1,
    )
    per_ticket = episodes.utility.reshape(tickets.size, job.n_trj)
    utility = per_ticket.mean(axis=1)
    if job.features is not None:
        ends = job.features.ends
        per_episode = episode_summaries(
            episodes.utility,
            episodes.feature_sums,
            episodes.terminated if ends else None,
            episodes.end_state if ends else None,
        )
        means = mean_summaries(per_episode, tickets.size, mix.counts)
        distance = job.features.distance(means)
        if episodes.stopped_distance is None:
            return TicketResults(tickets, theta, utility, distance)
        complete = np.isnan(episodes.stopped_distance)
        distance[~complete] = episodes.stopped_distance[~complete]  # proven, ≥ its ε
        _nearest_utility(job, mix, utility, episodes.stopped, complete)
        return TicketResults(tickets, theta, utility, distance, complete)
    starts = mix.starts()
    by_policy = np.column_stack(
        [per_ticket[:, a : a + c].mean(axis=1) for a, c in zip(starts, mix.counts, strict=True)]
    )
    complete = np.ones(tickets.size, dtype=bool)
    if episodes.stopped is not None:
        complete = np.isnan(episodes.stopped[:, 0, 0])
        by_policy[~complete] = _nearest_utility(job, mix, utility, episodes.stopped, complete)
    distance = job.statistic.distance(job.data_means, by_policy, job.bounds)
    return TicketResults(tickets, theta, utility, distance, complete)


def _nearest_utility(
    job: TicketJob, mix: PolicyMix, utility: np.ndarray, stopped: np.ndarray, complete: np.ndarray
) -> np.ndarray:
    """A stopped ticket's utility: per policy the point of its bounds [lo, hi] nearest
    Û_dat,i (returned), their mix into ``utility`` (in place)."""
    lo, hi = stopped[~complete, 0], stopped[~complete, 1]
    by_policy = np.clip(job.data_means, lo, hi)
    share = np.asarray(mix.counts, dtype=np.float64) / job.n_trj
    utility[~complete] = (by_policy * share).sum(axis=1)
    return by_policy


def _certainly_far(job: TicketJob, threshold: np.ndarray) -> StopSummaries:
    """Groups whose features distance is ≥ their threshold for any mean summaries inside
    the bounds, and that least distance (FeatureSummary.distance_floor)."""
    summary = job.features
    margin = 1e-9 * max(1.0, float(np.abs(summary.data).max()), job.statistic.u_range)

    def stop(low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        floor = summary.distance_floor(low.reshape(len(low), -1), high.reshape(len(high), -1))
        return floor >= threshold + margin, floor

    return stop


def _certainly_rejected(job: TicketJob, threshold: np.ndarray) -> StopGroups:
    """Groups whose distance is ≥ their threshold for any Û_k,i in [lo_i, hi_i].

    The margin covers the rounding between these partial sums and the final
    mean; it is far below any ε a user would set.
    """
    u_dat, bounds = job.data_means, job.bounds
    margin = 1e-9 * max(1.0, float(np.abs(u_dat).max()), job.statistic.u_range)

    def stop(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        nearest = np.clip(u_dat, lo, hi)
        return job.statistic.distance(u_dat, nearest, bounds) >= threshold + margin

    return stop
