"""Resource limits: oversized jobs are refused before any work, big leases run in passes."""

import numpy as np
import pytest
from test_net import result_msg

from abcrl import envs
from abcrl.net.codec import ProtocolError
from abcrl.net.jobspec import job_to_wire
from abcrl.net.messages import decode, encode
from abcrl.sequential import SolveSettings, ticket_job
from abcrl.services.common import DropLog, Inbox
from abcrl.services.coordinator.ledger import TicketLedger
from abcrl.services.sampler.passes import compute_in_passes
from abcrl.tickets import compute_tickets


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"n_trj": 100_000}, r"N_trj × H \(steps per ticket\) = 45,900,000 exceeds"),
        ({"n_rol": 20_000}, r"N_rol × H \(planner transitions\) = 9,180,000 exceeds"),
    ],
)
def test_a_job_too_big_for_memory_is_refused_when_it_is_defined(fields, message):
    with pytest.raises(ValueError, match=message):
        SolveSettings(**fields)


def test_an_oversized_job_spec_from_the_wire_is_refused():
    settings = SolveSettings(statistic="hoeffding")
    wire = job_to_wire("job-1", ticket_job(envs.make("pendulum"), 7.0, settings))
    wire["n_trj"] = 10**6
    with pytest.raises(ProtocolError, match="N_trj × H = 459,000,000 exceeds the limit"):
        decode(encode_unchecked("job_spec", wire), "job_spec")


def encode_unchecked(kind, body):
    """The bytes a hostile peer could send: encode without the outgoing check."""
    import msgpack

    from abcrl.net.codec import encode_array

    wire = {k: (encode_array(v) if isinstance(v, np.ndarray) else v) for k, v in body.items()}
    return msgpack.packb({"v": 1, "type": kind, **wire}, use_bin_type=True)


def test_a_lease_longer_than_a_block_is_refused():
    body = {"job": "job-1", "status": "lease", "lease": 1, "k0": 0, "k1": 10_001}
    with pytest.raises(ProtocolError, match="empty or too long"):
        decode(encode_unchecked("lease", body), "lease")
    assert decode(encode("lease", {**body, "k1": 10_000}), "lease")[1]["k1"] == 10_000


def test_a_lease_is_computed_in_passes_with_the_same_results():
    job = ticket_job(envs.make("mountain-car"), -80.0, SolveSettings(statistic="utility"))
    whole = compute_tickets(job, 3, 12)
    passes = compute_in_passes(job, 3, 12, max_rows=250)  # 2 tickets of 100 episodes a pass
    for field in ("ticket", "theta", "utility", "distance", "complete"):
        assert np.array_equal(getattr(whole, field), getattr(passes, field)), field


def test_a_full_inbox_refuses_and_counts_but_never_drops_membership():
    import logging

    drop = DropLog(logging.getLogger("test"))
    refused = []
    box = Inbox(drop, refuse=refused.append, maxsize=2)
    for i in range(4):
        box.put(("result", i))
    box.put(("sampler", "join"), always=True)
    assert refused == [("result", 2), ("result", 3)]
    assert drop.counts["overload"] == 2
    assert [box.get_nowait() for _ in range(3)] == [
        ("result", 0),
        ("result", 1),
        ("sampler", "join"),
    ]


def test_a_result_under_another_workers_lease_is_refused():
    led = TicketLedger(n_sam=10, epsilon=0.1, max_rounds=2, n_params=2)
    lease = led.issue("s-1", 0.0)
    m = result_msg(k0=lease.k0, k1=lease.k1)
    args = (lease.k0, lease.k1, m["theta"], m["utility"], m["distance"], 1.0)
    with pytest.raises(KeyError):
        led.record(lease.id, "s-2", *args)  # right lease and range, wrong worker
    assert led.record(lease.id, "s-1", *args) == (lease.k1 - lease.k0, 0)
