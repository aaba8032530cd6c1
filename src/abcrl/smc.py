"""ABC-SMC: a population of models refined generation by generation (``--sampler smc``).

See docs/algorithm.md#abc-smc. Rejection draws every model from the prior
again at each ε; ABC-SMC (Beaumont et al. 2009, Del Moral et al. 2012's
adaptive ε) proposes from the last generation instead:

1. generation 0: the N nearest of ⌈N / q⌉ prior draws (tickets 0 …), equal weights;
2. generation g: ε_g is the q-quantile of generation g − 1's distances; ticket
   k of the generation draws an ancestor by weight from generation g − 1,
   perturbs it with a Gaussian kernel (by default the ancestor's own covariance
   from its neighbours within ε_g; or twice the population's), redrawn from the
   same stream until it is inside the prior's support, and simulates it; the
   first N tickets by number with d < ε_g are the generation, weighted
   π(θ) / Σ_j w_j K(θ | θ_j);
3. stop at ``generations``, when ε reaches ``epsilon``, when the simulations
   reach ``budget``, or when fewer than N of a generation's ⌈N / min_acceptance⌉
   tickets are accepted (the generation before is the answer);
4. the last generation, drawn one by one by weight (from the stream (seed, PLAN,
   6)): the first is the model planned in, a draw from the weighted posterior.

Each generation is a rejection job of its own (tickets 0, 1, … within it);
ticket i of generation g draws its θ and episodes from the stream (seed,
TICKET, g · 2³² + i) alone (abcrl.proposal), so a generation's answer does not
depend on who computed which ticket. Generation 0's tickets are the
rejection sampler's own.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from abcrl.checks import check_choice, check_int, check_real
from abcrl.limits import MAX_JOB_TICKETS
from abcrl.priors import Prior
from abcrl.proposal import MAX_KERNEL_VALUES, MAX_POPULATION, Proposal, log_sum_exp
from abcrl.rejection import AbcResult, AbcSettings, NoModelAccepted, abc_rl
from abcrl.seeding import Purpose, stream
from abcrl.tickets import EarlyRejection

#: Numbers of the (N, N, P) arrays a generation's kernels and weights take (~0.5 GB).
MAX_PAIR_VALUES = 1 << 26
#: A generation whose effective size 1/Σw² is below this share of N is resampled before
#: the next proposes from it (the usual SMC rule; docs/results.md#smc measured it).
RESAMPLE_BELOW = 0.5
#: SmcSettings.kernel's choices.
KERNELS = ("local", "global")


@dataclass(frozen=True)
class SmcSettings:
    population: int = 200  # N
    quantile: float = 0.3  # q (0.5 measured worse: docs/results.md#smc)
    generations: int = 8
    #: Stop once ε is at or below this (0: never).
    epsilon: float = 0.0
    #: Stop once this many tickets are needed (0: no budget; SmcResult.generations).
    budget: int = 0
    #: A generation whose acceptance rate would fall below this ends the run.
    min_acceptance: float = 0.02
    #: The perturbation kernel: "local" (each ancestor its own covariance, from its
    #: neighbours within the next ε) or "global" (twice the population's covariance).
    kernel: str = "local"

    def __post_init__(self) -> None:
        check_int("smc population", self.population, low=2, high=MAX_POPULATION)
        check_real("smc quantile", self.quantile, low=0, high=1, low_open=True, high_open=True)
        check_int("smc generations", self.generations, low=1, high=1000)
        check_real("smc epsilon", self.epsilon, low=0)
        check_int("smc budget", self.budget, low=0, high=MAX_JOB_TICKETS)
        check_real("smc min_acceptance", self.min_acceptance, low=0, high=1, low_open=True)
        check_choice("smc kernel", self.kernel, KERNELS)

    def check_size(self, n_params: int) -> None:
        """ValueError if a run could need more tickets than a job may hold, or a proposal
        more kernel numbers than a job spec carries (the local kernel: N × P²)."""
        total = self.first_draws + (self.generations - 1) * self.draws
        if total > MAX_JOB_TICKETS:
            raise ValueError(
                f"ABC-SMC may need ⌈N/q⌉ + (generations − 1)·⌈N/min_acceptance⌉ = {total:,} "
                f"tickets, over the limit of {MAX_JOB_TICKETS:,}"
            )
        pairs = self.population**2 * n_params  # the kernels' and weights' (N, N, P) arrays
        if pairs > MAX_PAIR_VALUES:
            raise ValueError(
                f"a population of {self.population} over {n_params} parameters needs "
                f"N² × P = {pairs:,} numbers per generation, over the limit of "
                f"{MAX_PAIR_VALUES:,}: a smaller population"
            )
        factors = (self.population if self.kernel == "local" else 1) * n_params**2
        if factors > MAX_KERNEL_VALUES:
            raise ValueError(
                f"the {self.kernel} kernel of a population of {self.population} over "
                f"{n_params} parameters holds {factors:,} numbers, over the limit of "
                f"{MAX_KERNEL_VALUES:,}: a smaller population, or kernel = global"
            )

    @property
    def first_draws(self) -> int:
        """Generation 0's prior draws."""
        return math.ceil(self.population / self.quantile)

    @property
    def draws(self) -> int:
        """Tickets offered to each later generation."""
        return math.ceil(self.population / self.min_acceptance)


def weights_of(prior: Prior, proposal: Proposal, theta: np.ndarray) -> np.ndarray:
    """Normalised importance weights π(θ_i) / Σ_j w_j K(θ_i | θ_j)."""
    log_w = prior.log_density(theta) - proposal.log_mixture(theta)
    return np.exp(log_w - log_sum_exp(log_w))


#: Runs one generation as a rejection job: (job, settings) → the accepted tickets
#: (abcrl.rejection.abc_rl in this process; a cluster's coordinator on a cluster).
Sampler = Callable[[object, AbcSettings], AbcResult]


@dataclass
class SmcResult:
    """The last generation (an AbcResult whose posterior is in :func:`weighted_order`, its
    first row the model planned in), its weights, and per generation ε, the tickets
    needed so far, and how many it accepted."""

    accepted: AbcResult
    weights: np.ndarray
    generations: list[dict]
    #: Generation 0: prior draws, as the rejection sampler's first round.
    first: AbcResult


def abc_smc(
    job,
    settings: SmcSettings,
    *,
    sampler: Sampler = abc_rl,
    block: int = 125,
    on_generation: Callable[[dict, object, np.ndarray], None] | None = None,
) -> SmcResult:
    """ABC-SMC on the TicketJob ``job``. Each generation is a rejection job of its own,
    tickets 0 … within it. Where ``job`` may stop tickets early (early rejection on, and
    bounds for its statistic on its engine), generations g ≥ 1 stop theirs at ε_g: a
    generation keeps only its accepted tickets' distances, and those are never stopped,
    so the answer is the same. ``on_generation(record, population, weights)`` hears each
    generation kept."""
    stop_early = job.early_rejection is not None
    job = replace(job, early_rejection=None, proposal=None)
    n = settings.population
    first = sampler(job, AbcSettings(
        n_sam=settings.first_draws, nearest=True, accept=n, early_rejection=False, block=block,
    ))  # fmt: skip
    pop, weights = first.posterior, np.full(n, 1.0 / n)
    epsilon, simulated = first.epsilon, first.tickets_simulated
    # ``needed``: the tickets each generation needed (to its N-th acceptance), the same
    # wherever it ran; the budget counts these. ``simulated`` may be more: a cluster's
    # samplers run ahead of the decision.
    needed = settings.first_draws
    generations = [{"epsilon": epsilon, "needed": needed, "accepted": len(pop)}]
    accepted = first
    if on_generation is not None:
        on_generation(generations[-1], pop, weights)
    for g in range(1, settings.generations):
        if epsilon <= settings.epsilon or (settings.budget and needed >= settings.budget):
            break
        draws = settings.draws
        if settings.budget:
            draws = max(1, min(draws, settings.budget - needed))
        eps_g = float(np.quantile(pop.distance, settings.quantile))
        if not eps_g > 0:  # the population matches the data exactly: ε cannot shrink
            break
        local = settings.kernel == "local"
        rng = stream(job.seed, Purpose.SMC, g)
        theta, w, dist = resampled(pop.theta, weights, pop.distance, rng)
        proposal = Proposal.of(
            g, theta, w, distance=dist if local else None, epsilon=eps_g if local else None,
        )  # fmt: skip
        early = EarlyRejection(eps_g, draws) if stop_early else None
        try:
            acc = sampler(replace(job, proposal=proposal, early_rejection=early), AbcSettings(
                n_sam=draws, epsilon=eps_g, max_rounds=1, accept=n, early_rejection=stop_early,
                block=block,
            ))  # fmt: skip
        except NoModelAccepted:
            needed += draws
            simulated += draws
            generations.append({"epsilon": eps_g, "needed": needed, "accepted": 0})
            break
        simulated += acc.tickets_simulated
        full = len(acc.posterior) == n
        needed += int(acc.posterior.ticket.max()) + 1 if full else draws
        generations.append(
            {"epsilon": eps_g, "needed": needed, "accepted": len(acc.posterior)}
        )
        if not full:  # the acceptance floor (or the budget): the last generation stands
            break
        pop, accepted, epsilon = acc.posterior, acc, eps_g
        weights = weights_of(job.prior, proposal, pop.theta)
        if on_generation is not None:
            on_generation(generations[-1], pop, weights)
    order = weighted_order(weights, stream(job.seed, Purpose.PLAN, 6))
    pop, weights = pop.take(order), weights[order]
    accepted = replace(
        accepted, ticket=int(pop.ticket[0]), theta=pop.theta[0], distance=float(pop.distance[0]),
        utility=float(pop.utility[0]), posterior=pop, epsilon=epsilon, rounds=len(generations),
        tickets_simulated=simulated,
    )  # fmt: skip
    return SmcResult(accepted, weights, generations, first)


def effective_size(weights: np.ndarray) -> float:
    """1 / Σ w², for normalised weights: how many equal-weight models they are worth."""
    return float(1.0 / np.sum(np.square(weights)))


def resampled(
    theta: np.ndarray, weights: np.ndarray, distance: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ancestors the next generation proposes from: the population as it is, or, when
    its effective size is below RESAMPLE_BELOW × N, N of its models drawn by weight, with
    equal weights. Degenerate weights otherwise narrow the local kernel (a few heavy
    models set every ancestor's covariance) and the next weights degenerate further."""
    n = len(weights)
    if effective_size(weights) >= RESAMPLE_BELOW * n:
        return theta, weights, distance
    pick = np.sort(rng.choice(n, size=n, replace=True, p=weights / weights.sum()))
    return theta[pick], np.full(n, 1.0 / n), distance[pick]


def weighted_order(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The population's rows drawn one by one without replacement, each with probability
    its weight among those left: the first is a draw from the weighted posterior (the
    model Thompson sampling plans in), the first K are K such draws for --plan-models.
    The lowest ticket would be a draw from the unweighted population, which the weights
    exist to correct."""
    w = np.asarray(weights, dtype=np.float64)
    if not np.all(w > 0):  # a weight that underflowed to 0 still takes its turn, last
        w = np.where(w > 0, w, np.finfo(np.float64).tiny)
    return rng.choice(w.size, size=w.size, replace=False, p=w / w.sum())


__all__ = [
    "SmcResult", "SmcSettings", "abc_smc", "effective_size", "resampled", "weighted_order",
    "weights_of",
]
