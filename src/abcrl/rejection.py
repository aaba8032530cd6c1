"""ABC-RL-Sample and ABC-RL with ε doubling (paper Algorithms 1–2).

See docs/algorithm.md#rounds-and-epsilon-doubling.

Round r owns tickets [r·N_sam, (r+1)·N_sam) and threshold ε_r = ε₀·2^r. The
accepted model is the lowest ticket of the earliest round with d_k < ε_r. Draws
rejected at ε_r are not re-judged at 2ε_r (they would no longer be prior
draws): each round draws afresh. This is the sequential reference that the
distributed coordinator must reproduce bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from abcrl.checks import check_int, check_real
from abcrl.limits import check_epsilon_doublings
from abcrl.tickets import (
    TicketJob,
    TicketResults,
    compute_checked,
    round_epsilon,
)


@dataclass(frozen=True)
class AbcSettings:
    n_sam: int = 1000  # prior draws per ε level
    epsilon: float = 1e-2  # ε₀
    max_rounds: int = 30  # ε doublings allowed before giving up (ε₀·2^29 ≈ 5·10⁸ ε₀)
    block: int = 125  # tickets per vectorised pass; changes speed, never the answer
    #: Stop simulating a ticket once its rejection is certain (abcrl.tickets).
    #: Changes speed and rejected tickets' reported distances, never the answer.
    early_rejection: bool = True
    #: Keep the K lowest accepted tickets of the deciding round: a posterior
    #: sample of size ≤ K (K = 1 is Algorithm 2). The model planned in is the first.
    accept: int = 1
    #: Instead of ε levels, keep the ``accept`` nearest of the N_sam draws (ε is then
    #: the largest distance kept): a posterior of exactly K at the tolerance the data
    #: allow, whatever the statistic's scale. Needs every distance (no early rejection).
    nearest: bool = False

    def __post_init__(self) -> None:
        note = " (a threshold ≤ 0 never doubles into a positive one)"
        check_real("epsilon", self.epsilon, low=0, low_open=True, note=note)
        for name in ("n_sam", "max_rounds", "block", "accept"):
            check_int(name, getattr(self, name), low=1)
        check_epsilon_doublings(self.epsilon, self.max_rounds)
        if self.nearest and self.accept > self.n_sam:
            raise ValueError(
                f"accept = {self.accept}: the nearest rule keeps at most the N_sam = "
                f"{self.n_sam} draws"
            )


class NoModelAccepted(RuntimeError):
    """Raised when max_rounds levels of ε passed without an acceptance."""

    @classmethod
    def after(cls, n_sam: int, epsilon0: float, max_rounds: int) -> NoModelAccepted:
        last = round_epsilon(epsilon0, max_rounds - 1)
        return cls(
            f"no model accepted in {max_rounds} rounds of {n_sam} draws "
            f"(ε went from {epsilon0:g} to {last:g}); "
            "raise --max-rounds or --epsilon ([abc] max_rounds, epsilon in a job file), or check "
            "that the prior covers the data"
        )


@dataclass
class AbcResult:
    ticket: int
    theta: np.ndarray
    distance: float
    utility: float  # Û_k of the accepted model
    epsilon: float  # the level that accepted it
    rounds: int  # levels tried, the accepting one included
    tickets_simulated: int
    #: The accepted tickets kept (AbcSettings.accept of them at most), lowest first;
    #: a sampler that keeps only the answer gets that one ticket.
    posterior: TicketResults | None = None
    #: Every ticket simulated, in ticket order (for reports: ε levels, distances).
    tickets: TicketResults | None = None

    def __post_init__(self) -> None:
        if self.posterior is None:
            self.posterior = TicketResults(
                np.array([self.ticket]),
                np.asarray(self.theta, dtype=np.float64)[None, :],
                np.array([self.utility]),
                np.array([self.distance]),
            )


def round_range(r: int, n_sam: int) -> tuple[int, int]:
    """The tickets [k0, k1) of round r."""
    return r * n_sam, (r + 1) * n_sam


def abc_rl_sample(
    job: TicketJob,
    epsilon: float,
    k0: int,
    n_sam: int,
    *,
    block: int = 125,
    first_only: bool = True,
    want: int = 1,
    record: list[TicketResults] | None = None,
) -> tuple[TicketResults, int]:
    """Algorithm 1 over tickets [k0, k0 + n_sam): the accepted results and tickets simulated.

    With ``first_only`` (τ = {|M̂| = want}) it stops at the block holding the
    ``want``-th lowest accepted ticket and returns those; otherwise it returns
    every accepted ticket of the round.
    """
    early = job.early_rejection
    if early is not None and early.threshold(np.array([k0, k0 + n_sam - 1])).min() < epsilon:
        raise ValueError(
            f"the job stops tickets at thresholds below ε = {epsilon:g} for tickets "
            f"[{k0}, {k0 + n_sam}): it would reject tickets this round accepts"
        )
    accepted: list[TicketResults] = []
    simulated = 0
    for b0 in range(k0, k0 + n_sam, block):
        b1 = min(b0 + block, k0 + n_sam)
        res = compute_checked(job, b0, b1)
        if record is not None:
            record.append(res)
        simulated += b1 - b0
        hit = np.flatnonzero(res.distance < epsilon)
        if hit.size:
            accepted.append(res.take(hit))
            if first_only and sum(len(a) for a in accepted) >= want:
                got = TicketResults.concat(accepted)
                return got.take(np.arange(want)), simulated
    if not accepted:
        p = job.prior.dim
        empty = TicketResults(np.empty(0, np.int64), np.empty((0, p)), np.empty(0), np.empty(0))
        return empty, simulated
    return TicketResults.concat(accepted), simulated


def nearest_tickets(distance: np.ndarray, k: int) -> np.ndarray:
    """The nearest rule: indices of the ``k`` smallest finite distances (ties to the lower
    index), in index order. NoModelAccepted when no distance is finite."""
    finite = np.flatnonzero(np.isfinite(distance))
    if not finite.size:
        raise NoModelAccepted(
            f"none of the {distance.size} draws has a finite distance; check the simulator"
        )
    order = finite[np.argsort(distance[finite], kind="stable")]
    return np.sort(order[:k])


def abc_nearest(job: TicketJob, settings: AbcSettings) -> AbcResult:
    """The nearest rule over tickets [0, N_sam); the model planned in is the lowest ticket
    kept (as the doubling rule's), a draw from the kept sample."""
    n, block = settings.n_sam, settings.block
    res = TicketResults.concat(
        [compute_checked(job, b0, min(b0 + block, n)) for b0 in range(0, n, block)]
    )
    post = res.take(nearest_tickets(res.distance, settings.accept))
    return _accepted(post, float(post.distance.max()), 1, n, res)


def _accepted(
    post: TicketResults, epsilon: float, rounds: int, simulated: int, tickets: TicketResults
) -> AbcResult:
    """The result of a decision: the kept tickets, the first of them the model planned in."""
    return AbcResult(
        ticket=int(post.ticket[0]),
        theta=post.theta[0].copy(),
        distance=float(post.distance[0]),
        utility=float(post.utility[0]),
        epsilon=epsilon,
        rounds=rounds,
        tickets_simulated=simulated,
        posterior=post,
        tickets=tickets,
    )


def check_early_rejection(job: TicketJob, settings: AbcSettings) -> None:
    """A job must stop tickets at exactly the ε levels its ABC judges them at."""
    early = job.early_rejection
    if early is not None and settings.nearest:
        raise ValueError("the nearest rule needs every distance: the job must not stop tickets")
    if early is not None and (early.epsilon0, early.n_sam) != (settings.epsilon, settings.n_sam):
        raise ValueError(
            f"the job's early rejection uses ε₀ {early.epsilon0:g}, N_sam {early.n_sam}; "
            f"ABC runs with ε₀ {settings.epsilon:g}, N_sam {settings.n_sam}"
        )


def abc_rl(job: TicketJob, settings: AbcSettings = AbcSettings()) -> AbcResult:
    """Algorithm 2: the lowest accepted ticket, doubling ε after each empty round (or
    the nearest rule, :func:`abc_nearest`)."""
    check_early_rejection(job, settings)
    if settings.nearest:
        return abc_nearest(job, settings)
    simulated = 0
    seen: list[TicketResults] = []
    for r in range(settings.max_rounds):
        eps = round_epsilon(settings.epsilon, r)
        k0, _ = round_range(r, settings.n_sam)
        acc, n = abc_rl_sample(
            job, eps, k0, settings.n_sam, block=settings.block, want=settings.accept, record=seen
        )
        simulated += n
        if len(acc):
            return _accepted(acc, eps, r + 1, simulated, TicketResults.concat(seen))
    raise NoModelAccepted.after(settings.n_sam, settings.epsilon, settings.max_rounds)
