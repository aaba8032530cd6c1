"""The coordinator's ticket ledger, without a network: it decides as abc_rl() does."""

import itertools

import numpy as np
import pytest

from abcrl import envs
from abcrl.rejection import AbcSettings, NoModelAccepted, abc_rl
from abcrl.sequential import SolveSettings, ticket_job
from abcrl.services.coordinator.ledger import RESULT_GRACE, TicketLedger
from abcrl.tickets import compute_tickets


def feed(ledger, distances, worker="w", now=0.0):
    """Lease and answer everything, in lease order, with the given distances."""
    while ledger.decision is None:
        lease = ledger.issue(worker, now)
        if lease is None:
            return
        d = np.asarray(distances[lease.k0 : lease.k1], dtype=float)
        ledger.record(lease.id, worker, lease.k0, lease.k1, np.zeros((d.size, 1)), d, d, now + 1)


def test_ledger_accepts_the_lowest_ticket_of_the_earliest_round():
    d = np.full(40, 5.0)
    d[13] = 0.5  # round 1 (ε 2·0.3 = 0.6)… but round 2 (ε 1.2) has lower d at 25: irrelevant
    d[25] = 0.0
    led = TicketLedger(n_sam=10, epsilon=0.3, max_rounds=4, n_params=1)
    feed(led, d)
    assert led.decision.ticket == 13 and led.decision.epsilon == pytest.approx(0.6)
    assert led.decision.rounds == 2


def test_ledger_waits_for_every_lower_ticket():
    led = TicketLedger(n_sam=10, epsilon=1.0, max_rounds=2, n_params=1, first_block=2)
    a, b = led.issue("a", 0), led.issue("b", 0)
    assert (a.k0, a.k1, b.k0, b.k1) == (0, 2, 2, 4)
    led.record(b.id, "b", 2, 4, np.zeros((2, 1)), np.zeros(2), np.zeros(2), 1)  # 2 accepts
    assert led.decision is None  # ticket 0 or 1 might accept too
    led.record(a.id, "a", 0, 2, np.zeros((2, 1)), np.zeros(2), np.array([5.0, 0.0]), 1)
    assert led.decision.ticket == 1


def test_ledger_reissues_a_dead_workers_leases_and_ignores_duplicates():
    led = TicketLedger(n_sam=10, epsilon=1.0, max_rounds=2, n_params=1, first_block=3)
    lost = led.issue("dead", 0)
    assert led.release_worker("dead") == [(lost.k0, lost.k1)]
    again = led.issue("alive", 0)
    assert (again.k0, again.k1) == (lost.k0, lost.k1)
    rows = (np.zeros((3, 1)), np.zeros(3), np.full(3, 9.0))
    assert led.record(again.id, "alive", 0, 3, *rows, 1) == (3, 0)
    assert led.record(lost.id, "dead", 0, 3, *rows, 2) == (0, 3)  # late, ignored
    with pytest.raises(KeyError):
        led.record(999, "x", 0, 3, *rows, 2)  # never leased
    with pytest.raises(KeyError):
        led.record(again.id, "alive", 0, 2, *[r[:2] for r in rows], 2)  # not the leased range


def lease_all(led: TicketLedger, workers: list[str], now: float) -> list:
    """Every lease the workers may take now (each holds up to two, as samplers do)."""
    out = []
    for w in workers:
        while (lease := led.issue(w, now)) is not None:
            out.append(lease)
    return out


def test_ledger_expires_leases_and_bounds_its_lookahead():
    """Leases reach past the scan by the window (a round) or, if more, by room for the
    two leases in flight of every worker now working (holding a lease, having answered
    one); a name that never answers, or has gone, adds nothing; never past the last
    round's tickets."""
    led = TicketLedger(
        n_sam=10, epsilon=1.0, max_rounds=3, n_params=1, first_block=4, lease_seconds=5
    )
    issued = lease_all(led, ["w0", "fake"], 0)  # none has answered: the window alone
    assert [(x.k0, x.k1) for x in issued] == [(0, 4), (4, 8), (8, 10)] and led.reach() == 10
    assert lease_all(led, [f"f{i}" for i in range(50)], 0) == []  # names add no room
    rows = (np.zeros((4, 1)), np.zeros(4), np.full(4, 9.0))
    led.record(issued[0].id, "w0", 0, 4, *rows, 0.01)  # w0 works, fast: big next blocks
    assert led.block_size("w0") > 10 and led.reach() == 2 * led.block_size("w0")
    more = lease_all(led, ["w0"], 0.01)
    assert [(x.k0, x.k1) for x in more] == [(10, 30)]  # past the window, to the last round
    assert len(led.expire(10.0)) == 3
    assert led.reach() == 10  # w0 holds nothing now: gone or between leases
    assert (led.issue("v", 10).k0) == 4
    led.release_worker("w0")
    assert led.reach() == 10 and led._room_total == 0


def test_ledger_holds_each_worker_to_two_leases():
    led = TicketLedger(n_sam=100, epsilon=1.0, max_rounds=3, n_params=1, first_block=4)
    a, b = led.issue("w", 0), led.issue("w", 0)
    assert led.issue("w", 0) is None and led.holding == {"w": 2}  # a flood under one name
    assert led.issue("v", 0).k0 == 8  # others are served as before
    rows = (np.zeros((4, 1)), np.zeros(4), np.full(4, 9.0))
    assert led.record(a.id, "w", 0, 4, *rows, 1) == (4, 0)
    assert led.issue("w", 1).k0 == 12 and b.k0 == 4  # an answered lease frees a place


def test_ledger_gives_no_more_leases_to_a_worker_whose_results_never_arrive():
    led = TicketLedger(n_sam=100, epsilon=1.0, max_rounds=3, n_params=1, first_block=4)
    lost = led.issue("denied", 0)
    assert lost.deadline == led.first_lease_seconds  # not the full lease time
    assert led.expire(led.first_lease_seconds + 1) == [lost]
    # It says it sent a result: late or lost, it gets nothing; lost once the grace is over.
    assert led.issue("denied", 40, sent=1) is None
    assert not led.results_lost("denied", 1, 40)
    assert led.results_lost("denied", 1, 40 + RESULT_GRACE + 1)
    rows = (np.zeros((4, 1)), np.zeros(4), np.full(4, 9.0))
    led.record(lost.id, "denied", lost.k0, lost.k1, *rows, 50)  # one arrives after all
    assert not led.results_lost("denied", 1, 51)
    assert led.issue("denied", 51, sent=1) is not None


def test_a_worker_slower_than_its_first_lease_is_not_called_lost():
    """A slow simulator (or a loaded host) outlasts the first lease; the sampler has sent
    nothing yet. Its result then trails the lease request sent right after it."""
    led = TicketLedger(n_sam=100, epsilon=1.0, max_rounds=3, n_params=1, first_block=4)
    slow = led.issue("slow", 0)
    led.expire(led.first_lease_seconds + 1)
    assert not led.results_lost("slow", 0, 35)  # still computing: nothing sent
    assert not led.results_lost("slow", 1, 38)  # sent, overtaken by this request
    assert led.issue("slow", 38, sent=1) is None  # wait for it
    rows = (np.zeros((4, 1)), np.zeros(4), np.full(4, 9.0))
    led.record(slow.id, "slow", slow.k0, slow.k1, *rows, 38.01)
    assert not led.results_lost("slow", 1, 60)
    assert led.issue("slow", 38.02, sent=1) is not None


def test_ledger_gives_up_like_abc_rl():
    led = TicketLedger(n_sam=5, epsilon=0.1, max_rounds=2, n_params=1)
    with pytest.raises(NoModelAccepted, match="no model accepted in 2 rounds of 5 draws"):
        feed(led, np.full(10, 9.0))


def test_ledger_reproduces_abc_rl_whatever_the_order_of_results():
    sim = envs.make("pendulum")
    abc = AbcSettings(n_sam=60, epsilon=0.005)
    job = ticket_job(sim, 7.3, SolveSettings(n_dat=10, statistic="utility", seed=4, abc=abc))
    ref = abc_rl(job, abc)
    everything = compute_tickets(job, 0, 60 * (ref.rounds + 1))
    rng = np.random.default_rng(0)
    for _ in range(5):
        led = TicketLedger(n_sam=60, epsilon=0.005, max_rounds=30, n_params=6, first_block=7)
        leases = []
        workers = [f"w{i}" for i in range(4)]  # each holds up to two leases, as samplers do
        leases += lease_all(led, workers, 0)
        while led.decision is None:
            rng.shuffle(leases)
            lease = leases.pop()
            sl = slice(lease.k0, lease.k1)
            led.record(
                lease.id,
                lease.worker,
                lease.k0,
                lease.k1,
                everything.theta[sl],
                everything.utility[sl],
                everything.distance[sl],
                1.0,
            )
            leases += lease_all(led, workers, 1.0)
        assert led.decision.ticket == ref.ticket
        assert np.array_equal(led.decision.theta, ref.theta)
        assert led.decision.epsilon == ref.epsilon


def test_a_preloaded_ledger_leases_only_the_missing_tickets_and_decides_the_same():
    from abcrl.tickets import TicketResults

    d = np.array([5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 0.0, 5.0, 0.0, 5.0])  # ticket 6 accepts
    ref = TicketLedger(n_sam=10, epsilon=0.1, max_rounds=1, n_params=1)
    feed(ref, d)
    led = TicketLedger(n_sam=10, epsilon=0.1, max_rounds=1, n_params=1, first_block=2)
    have = np.array([0, 1, 5, 7])  # journaled before the crash (6 was not)
    led.preload(TicketResults(have, np.zeros((4, 1)), np.zeros(4), d[have], np.ones(4, bool)))
    assert led.preloaded == 4 and led.decision is None
    leased = []
    while led.decision is None:
        lease = led.issue("w", 0.0)
        leased += range(lease.k0, lease.k1)
        n = lease.k1 - lease.k0
        led.record(lease.id, "w", lease.k0, lease.k1, np.zeros((n, 1)), d[lease.k0 : lease.k1],
                   d[lease.k0 : lease.k1], 1.0)  # fmt: skip
    assert not set(leased) & set(have.tolist())
    assert led.released_preloaded == 0
    assert led.decision.ticket == ref.decision.ticket == 6


@pytest.mark.parametrize("k", [1, 3])
def test_the_ledger_keeps_the_same_posterior_sample_as_abc_rl(k):
    sim = envs.make("pendulum")
    abc = AbcSettings(n_sam=60, epsilon=0.2, accept=k)
    job = ticket_job(sim, 7.3, SolveSettings(n_dat=10, statistic="utility", seed=4, abc=abc))
    ref = abc_rl(job, abc)
    everything = compute_tickets(job, 0, 60 * (ref.rounds + 1))
    led = TicketLedger(n_sam=60, epsilon=0.2, max_rounds=30, n_params=6, first_block=7, accept=k)
    rng = np.random.default_rng(1)
    leases = []
    workers = [f"w{i}" for i in range(4)]  # each holds up to two leases, as samplers do
    while led.decision is None:
        leases += lease_all(led, workers, 1.0)
        rng.shuffle(leases)
        lease = leases.pop()
        sl = slice(lease.k0, lease.k1)
        led.record(lease.id, lease.worker, lease.k0, lease.k1, everything.theta[sl],
                   everything.utility[sl], everything.distance[sl], 1.0)  # fmt: skip
    assert led.decision.samples == ref.posterior.ticket.tolist()
    assert len(ref.posterior) == k


def test_under_the_nearest_rule_the_ledger_waits_for_every_draw_and_keeps_the_nearest():
    d = np.full(30, 5.0)
    d[[4, 9, 17, 29]] = [0.7, 0.2, 0.7, 0.1]  # 4 and 17 tie: the lower one is kept
    led = TicketLedger(n_sam=30, epsilon=1e-9, max_rounds=3, n_params=1, accept=3,
                       nearest=True, first_block=7)  # fmt: skip
    a = led.issue("a", 0)
    led.record(a.id, "a", a.k0, a.k1, np.zeros((7, 1)), d[:7], d[:7], 1)
    assert led.decision is None and led.candidates() == 0
    feed(led, d)
    assert led.decision.samples == [4, 9, 29] and led.decision.ticket == 4
    assert led.decision.epsilon == 0.7 and led.decision.rounds == 1
    assert led.issue("a", 2) is None and led.limit == 30  # one level only


def test_the_nearest_ledger_decides_as_abc_rl_does_whatever_the_order_of_results():
    sim = envs.make("pendulum")
    abc = AbcSettings(n_sam=60, accept=4, nearest=True)
    job = ticket_job(sim, 7.3, SolveSettings(n_dat=10, statistic="utility", seed=4, abc=abc))
    assert job.early_rejection is None  # the nearest rule needs every distance
    ref = abc_rl(job, abc)
    every = compute_tickets(job, 0, 60)
    rng = np.random.default_rng(1)
    for _ in range(3):
        led = TicketLedger(n_sam=60, epsilon=abc.epsilon, max_rounds=30, n_params=6,
                           accept=4, nearest=True, first_block=7)  # fmt: skip
        leases = []
        names = (f"w{i}" for i in itertools.count())
        while (lease := led.issue(next(names), 0)) is not None:
            leases.append(lease)
        rng.shuffle(leases)
        for lease in leases:
            sl = slice(lease.k0, lease.k1)
            led.record(lease.id, lease.worker, lease.k0, lease.k1, every.theta[sl],
                       every.utility[sl], every.distance[sl], 1)  # fmt: skip
        assert led.decision.samples == ref.posterior.ticket.tolist()
        assert (led.decision.ticket, led.decision.epsilon) == (ref.ticket, ref.epsilon)


def test_a_worker_between_leases_is_not_held_back_by_another_workers_slow_lease():
    """A worker that answered all its leases and asks for the next counts its own room in
    the reach: else the lowest lease, held by a slower worker, makes it wait ("wait",
    ask again) with nothing in hand, busy 96 % instead of all the time."""
    led = TicketLedger(n_sam=10, epsilon=1.0, max_rounds=10**4, n_params=1, first_block=4)
    rows = lambda n: (np.zeros((n, 1)), np.zeros(n), np.full(n, 9.0))  # noqa: E731
    for w in ("w0", "w1"):  # both answer a first lease fast: big next blocks
        lease = led.issue(w, 0)
        led.record(lease.id, w, lease.k0, lease.k1, *rows(lease.k1 - lease.k0), 0.01)
    slow = led.issue("w1", 0.01)  # the lowest lease now, out for long
    assert slow.k0 == led.scan and led.block_size("w0") > 10
    for _ in range(3):  # w0 answers lease after lease while w1's is out
        lease = led.issue("w0", 0.01)
        assert lease is not None, (led.scan, led.frontier, led.reach())
        led.record(lease.id, "w0", lease.k0, lease.k1, *rows(lease.k1 - lease.k0), 0.02)


def test_one_fast_worker_between_leases_stays_within_the_window():
    """A lone sampler asks with nothing in hand: its leases still end at the window past
    the scan while the window has room (its own room counts only when nothing else
    would let it work), so a short job's decision does not wait for big surplus blocks."""
    led = TicketLedger(n_sam=10, epsilon=1.0, max_rounds=10**4, n_params=1, first_block=4)
    for _ in range(5):
        lease = led.issue("w", 0)
        assert lease.k1 - led.scan <= led.window, (lease, led.scan)
        n = lease.k1 - lease.k0
        led.record(lease.id, "w", lease.k0, lease.k1, np.zeros((n, 1)), np.zeros(n),
                   np.full(n, 9.0), 0.001)  # fmt: skip
    assert led.block_size("w") > led.window  # it would take more, were it let
