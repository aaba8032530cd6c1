"""The coordinator's ticket ledger: leases out, results in, the decision.

Pure bookkeeping, no transport, so that the rules of docs/algorithm.md#tickets can be tested
directly:

- a result is keyed by ticket; a duplicate is ignored (§2.3);
- a lease whose worker died or whose time ran out goes back to the pool, and
  the pool hands out the lowest free tickets first;
- the decision scans tickets in order, ε_k = ε₀·2^(k // N_sam), and accepts
  the first k with d_k < ε_k once every ticket below it is known: the lowest
  ticket of the earliest round, exactly as the sequential ABC-RL (§2.2);
- under the nearest rule the decision waits for all of [0, N_sam) and keeps the
  ``accept`` nearest (abcrl.rejection.nearest_tickets), as abc_nearest does.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from abcrl.limits import MAX_LEASES_PER_WORKER
from abcrl.rejection import NoModelAccepted, nearest_tickets, round_epsilon
from abcrl.services.pacing import next_batch
from abcrl.tickets import TicketResults


@dataclass
class Lease:
    id: int
    k0: int
    k1: int
    worker: str
    issued: float
    deadline: float


@dataclass
class Decision:
    ticket: int
    theta: np.ndarray
    utility: float
    distance: float
    epsilon: float
    rounds: int
    #: The accepted tickets kept (``accept`` at most), the decision's first.
    samples: list[int] = field(default_factory=list)


@dataclass
class WorkerStats:
    tickets: int = 0
    blocks: int = 0
    rate: float = 0.0  # tickets per second, smoothed
    #: The next lease's size (abcrl.services.pacing), and the pace of the last block.
    next_size: int = 0
    pace: float | None = None
    #: Leases that timed out without a result; with no block ever answered, the
    #: worker gets no more until one arrives (results that never arrive, e.g. an
    #: ACL denying its results key, must not stall the job lease after lease).
    expired: int = 0
    #: When the worker first said it had sent results none of which had arrived.
    claimed_at: float | None = None


#: How long a worker's results may trail its word that it sent them.
RESULT_GRACE = 5.0


def _unseen_results(stats: WorkerStats, sent: int) -> bool:
    """A lease of the worker timed out, it says it sent results, and none has arrived."""
    return bool(stats.expired and not stats.blocks and sent)


@dataclass
class TicketLedger:
    n_sam: int
    epsilon: float
    max_rounds: int
    n_params: int
    #: How far beyond the decision scan leases may reach (bounded look-ahead), at
    #: least: never less than every worker's leases in flight (:meth:`reach`).
    window: int = 0
    lease_seconds: float = 60.0
    #: A worker's first lease, before its rate is known, times out sooner.
    first_lease_seconds: float = 30.0
    #: How many accepted tickets of the deciding round to keep (AbcSettings.accept).
    accept: int = 1
    target_block_seconds: float = 0.3
    max_block: int = 2000
    first_block: int = 4
    #: Leases one worker may hold; it gets no more until one is answered or expires.
    max_leases_per_worker: int = MAX_LEASES_PER_WORKER
    #: The nearest rule (AbcSettings.nearest): one level, the ``accept`` nearest kept.
    nearest: bool = False

    scan: int = 0
    frontier: int = 0
    decision: Decision | None = None
    leases: dict[int, Lease] = field(default_factory=dict)
    #: lease id → (k0, k1, worker) of every lease ever issued: a result must match one.
    issued_ranges: dict[int, tuple[int, int, str]] = field(default_factory=dict)
    workers: dict[str, WorkerStats] = field(default_factory=dict)
    #: worker → leases it holds now (read from zenoh's threads: a result from a holder
    #: is never crowded out of the inbox).
    holding: dict[str, int] = field(default_factory=dict)
    #: Per worker that holds a lease and has answered one: room for its leases in flight
    #: (max_leases_per_worker × its block size); and their sum, kept as they change.
    _room: dict[str, int] = field(default_factory=dict)
    _room_total: int = 0
    results_in: int = 0
    #: Tickets loaded from a journal, and how many of them were leased out again (0).
    preloaded: int = 0
    released_preloaded: int = 0

    def __post_init__(self) -> None:
        self.limit = self.n_sam * (1 if self.nearest else self.max_rounds)
        if self.window <= 0:
            self.window = self.n_sam
        self._known = np.zeros(self.limit, dtype=bool)
        self._theta = np.zeros((self.limit, self.n_params))
        self._utility = np.zeros(self.limit)
        self._distance = np.zeros(self.limit)
        self._complete = np.zeros(self.limit, dtype=bool)
        self._free: list[tuple[int, int]] = []  # returned ranges, lowest first
        self._ids = itertools.count(1)
        self._from_journal = np.zeros(self.limit, dtype=bool)
        self._hits: list[int] = []  # accepted tickets of the round being decided
        #: The tickets the last :meth:`record` stored (for the journal).
        self.last_fresh = np.empty(0, dtype=np.int64)

    def preload(self, res: TicketResults) -> None:
        """Journaled results of an interrupted job: known, never leased again."""
        ticket = res.ticket
        if ticket.size == 0:
            return
        if ticket.min() < 0 or ticket.max() >= self.limit:
            raise ValueError(f"journaled tickets outside 0 … {self.limit - 1}")
        self._theta[ticket] = res.theta
        self._utility[ticket] = res.utility
        self._distance[ticket] = res.distance
        self._complete[ticket] = res.complete
        self._known[ticket] = True
        self._from_journal[ticket] = True
        self.preloaded = int(self._known.sum())
        # Everything below the highest journaled ticket that is missing goes to the pool.
        top = int(ticket.max()) + 1
        gaps = np.flatnonzero(~self._known[:top])
        if gaps.size:
            breaks = np.flatnonzero(np.diff(gaps) > 1)
            starts = np.concatenate(([gaps[0]], gaps[breaks + 1]))
            ends = np.concatenate((gaps[breaks], [gaps[-1]])) + 1
            for a, b in zip(starts, ends, strict=True):
                heapq.heappush(self._free, (int(a), int(b)))
        self.frontier = max(self.frontier, top)
        self._advance()

    # -- leases -------------------------------------------------------------

    def epsilon_of(self, k: int) -> float:
        return round_epsilon(self.epsilon, k // self.n_sam)

    def block_size(self, worker: str) -> int:
        stats = self.workers.get(worker)
        if stats is None or stats.next_size <= 0:
            return self.first_block
        return int(np.clip(stats.next_size, 1, self.max_block))

    def reach(self, asker: str | None = None) -> int:
        """How far past the scan leases go: the window, or room for the leases in flight
        of every worker now working (holding a lease, having answered one) if that is
        more. With the window alone, samplers that each hold two leases of ~0.3 s ran
        into it and waited ("wait", then ask again): two samplers were busy 84 % of the
        time, 97 % with this (benchmarks/cluster.py). A name that never answers, or has
        gone, adds nothing; the sum is kept as it changes, so a lease costs O(1).
        With ``asker`` (having answered one, holding none), its room too: :meth:`issue`
        asks so only when the lease would otherwise be refused."""
        room = self._room_total
        if asker is not None and asker not in self._room:
            room += self._room_of(asker)
        return max(self.window, room)

    def _room_of(self, worker: str) -> int:
        """Room for ``worker``'s leases in flight, once it has answered one (else 0)."""
        stats = self.workers.get(worker)
        answered = stats is not None and stats.blocks > 0
        return self.max_leases_per_worker * self.block_size(worker) if answered else 0

    def _recount(self, worker: str) -> None:
        room = self._room_of(worker) if self.holding.get(worker, 0) > 0 else 0
        self._room_total += room - self._room.pop(worker, 0)
        if room:
            self._room[worker] = room

    def issue(self, worker: str, now: float, sent: int = 0) -> Lease | None:
        """The next lease for ``worker``, or None when nothing may be handed out now.

        ``sent``: the result messages the worker says it has published.
        """
        if self.decision is not None:
            return None
        if _unseen_results(self.workers.setdefault(worker, WorkerStats()), sent):
            return None  # its results are late or lost: results_lost decides which
        if self.holding.get(worker, 0) >= self.max_leases_per_worker:
            return None  # its results are still on their way (or it is not what it says)
        size = self.block_size(worker)
        while self._free:
            k0, k1 = heapq.heappop(self._free)
            k0 = self._first_unknown(k0, k1)
            if k0 < k1:
                if k1 - k0 > size:  # give back the rest
                    heapq.heappush(self._free, (k0 + size, k1))
                    k1 = k0 + size
                return self._new_lease(k0, k1, worker, now)
        ceiling = min(self.limit, self.scan + self.reach())
        if self.frontier >= ceiling:
            # A worker between two leases holds none, so its room is not in the reach:
            # behind another's slow lowest lease it would wait with nothing in hand. Its
            # own room is counted then only: always counting it let one sampler's big
            # blocks of cheap tickets run far past the window (3x the tickets a short
            # job needs, and its decision waits for them).
            ceiling = min(self.limit, self.scan + self.reach(worker))
        if self.frontier >= ceiling:
            return None
        k0 = self.frontier
        k1 = min(k0 + size, ceiling)
        self.frontier = k1
        return self._new_lease(k0, k1, worker, now)

    def results_lost(self, worker: str, sent: int, now: float) -> bool:
        """Did ``worker``'s results stop on their way (e.g. a router's ACL denies its key)?

        Yes when a lease of it timed out, it says it has published ``sent`` > 0
        results, and none has arrived ``RESULT_GRACE`` seconds after it first said
        so (a result may be overtaken by the lease request sent after it). A
        worker that has sent nothing yet is slow, not lost: a simulator taking
        longer than a lease lasts (or a loaded host) must not cost it the job.
        """
        stats = self.workers.get(worker)
        if stats is None or not _unseen_results(stats, sent):
            return False
        if stats.claimed_at is None:
            stats.claimed_at = now
        return now - stats.claimed_at > RESULT_GRACE

    def _first_unknown(self, k0: int, k1: int) -> int:
        while k0 < k1 and self._known[k0]:
            k0 += 1
        return k0

    def _new_lease(self, k0: int, k1: int, worker: str, now: float) -> Lease:
        self.released_preloaded += int(self._from_journal[k0:k1].sum())
        stats = self.workers.get(worker)
        seconds = self.lease_seconds
        if stats is None or not stats.blocks:
            seconds = min(seconds, self.first_lease_seconds)
        lease = Lease(next(self._ids), k0, k1, worker, now, now + seconds)
        self.leases[lease.id] = lease
        self.issued_ranges[lease.id] = (k0, k1, worker)
        self.holding[worker] = self.holding.get(worker, 0) + 1
        self._recount(worker)
        return lease

    def _close(self, lease_id: int) -> Lease | None:
        """Take a lease out of the outstanding ones (answered or released)."""
        lease = self.leases.pop(lease_id, None)
        if lease is not None:
            left = self.holding.get(lease.worker, 0) - 1
            if left > 0:
                self.holding[lease.worker] = left
            else:
                self.holding.pop(lease.worker, None)
            self._recount(lease.worker)
        return lease

    def release(self, lease: Lease) -> None:
        """Back to the pool: its tickets will be handed out again."""
        self._close(lease.id)
        k0 = self._first_unknown(lease.k0, lease.k1)
        if k0 < lease.k1:
            heapq.heappush(self._free, (k0, lease.k1))

    def release_worker(self, worker: str) -> list[tuple[int, int]]:
        """Every lease of ``worker`` back to the pool; their ticket ranges, for the log."""
        mine = [lease for lease in self.leases.values() if lease.worker == worker]
        for lease in mine:
            self.release(lease)
        return [(lease.k0, lease.k1) for lease in mine]

    def expire(self, now: float) -> list[Lease]:
        late = [lease for lease in self.leases.values() if lease.deadline < now]
        for lease in late:
            self.release(lease)
            self.workers.setdefault(lease.worker, WorkerStats()).expired += 1
        return late

    # -- results ------------------------------------------------------------

    def record(
        self,
        lease_id: int,
        worker: str,
        k0: int,
        k1: int,
        theta: np.ndarray,
        utility: np.ndarray,
        distance: np.ndarray,
        now: float,
        complete: np.ndarray | None = None,
        check_theta: Callable[[np.ndarray], None] | None = None,
    ) -> tuple[int, int]:
        """Store a block's results; returns (new tickets, duplicate tickets).

        Raises KeyError("lease") for a range that was never leased as such to
        ``worker``, and
        ValueError for a θ of the wrong width or outside ``check_theta``'s valid set.
        """
        if self.issued_ranges.get(lease_id) != (k0, k1, worker):
            raise KeyError("lease")
        if theta.shape[1] != self.n_params:
            raise ValueError(f"θ has {theta.shape[1]} columns, the job has {self.n_params}")
        if check_theta is not None:  # ValueError: a θ no honest sampler could have drawn
            check_theta(theta)
        fresh = ~self._known[k0:k1]
        idx = np.arange(k0, k1)[fresh]
        self.last_fresh = idx
        self._theta[idx] = theta[fresh]
        self._utility[idx] = utility[fresh]
        self._distance[idx] = distance[fresh]
        self._complete[idx] = True if complete is None else complete[fresh]
        self._known[idx] = True
        lease = self._close(lease_id)
        stats = self.workers.setdefault(worker, WorkerStats())
        stats.tickets += int(fresh.sum())
        stats.blocks += 1
        if lease is not None and lease.worker == worker and now > lease.issued:
            elapsed = now - lease.issued
            rate = (k1 - k0) / elapsed
            stats.rate = rate if stats.rate == 0 else 0.5 * stats.rate + 0.5 * rate
            stats.next_size = next_batch(k1 - k0, elapsed, stats.pace, self.target_block_seconds)
            stats.pace = elapsed / (k1 - k0)
        self._recount(worker)
        self.results_in += int(fresh.sum())
        self._advance()
        return int(fresh.sum()), int((~fresh).sum())

    def _advance(self) -> None:
        if self.nearest:
            self._advance_nearest()
            return
        while self.decision is None and self.scan < self.limit and self._known[self.scan]:
            k = self.scan
            eps = self.epsilon_of(k)
            if self._distance[k] < eps:
                self._hits.append(k)
            self.scan += 1
            round_over = self.scan % self.n_sam == 0
            if self._hits and (len(self._hits) >= self.accept or round_over):
                self._decide(self._hits, eps, self._hits[0] // self.n_sam + 1)
                return
        if self.decision is None and self.scan >= self.limit:
            raise NoModelAccepted.after(self.n_sam, self.epsilon, self.max_rounds)

    def _advance_nearest(self) -> None:
        while self.scan < self.limit and self._known[self.scan]:
            self.scan += 1
        if self.decision is not None or self.scan < self.limit:
            return
        keep = [int(k) for k in nearest_tickets(self._distance[: self.limit], self.accept)]
        self._decide(keep, float(self._distance[keep].max()), 1)

    def _decide(self, samples: list[int], epsilon: float, rounds: int) -> None:
        """The decision: the kept tickets, the first of them the model planned in."""
        first = samples[0]
        self.decision = Decision(
            ticket=first,
            theta=self._theta[first].copy(),
            utility=float(self._utility[first]),
            distance=float(self._distance[first]),
            epsilon=epsilon,
            rounds=rounds,
            samples=list(samples),
        )

    @property
    def round(self) -> int:
        return min(self.scan, self.limit - 1) // self.n_sam

    def known(self) -> int:
        return int(self._known.sum())

    def known_tickets(self) -> np.ndarray:
        return np.flatnonzero(self._known)

    def results(self, idx: np.ndarray) -> TicketResults:
        """The stored results of known tickets ``idx``."""
        return TicketResults(
            idx, self._theta[idx], self._utility[idx], self._distance[idx], self._complete[idx]
        )

    def candidates(self) -> int:
        """Known tickets past the scan that pass their level (not yet decidable)."""
        k = np.arange(self.scan, self.frontier)
        if not k.size or self.nearest:
            return 0
        eps = round_epsilon(self.epsilon, k // self.n_sam)
        return int(np.count_nonzero(self._known[k] & (self._distance[k] < eps)))
