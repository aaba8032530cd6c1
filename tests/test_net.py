"""The wire format, without a network."""

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from abcrl import envs
from abcrl.net import keys
from abcrl.net.codec import ProtocolError, encode_array
from abcrl.net.jobspec import job_from_wire, job_to_wire
from abcrl.net.messages import SCHEMAS, decode, encode
from abcrl.sequential import SolveSettings, ticket_job
from abcrl.tickets import compute_tickets


def result_msg(k0=0, k1=3, p=2, **over):
    body = {
        "job": "job-1",
        "lease": 1,
        "worker": "s-1",
        "k0": k0,
        "k1": k1,
        "spec": "0" * 32,
        "theta": np.ones((k1 - k0, p)),
        "utility": np.zeros(k1 - k0),
        "distance": np.zeros(k1 - k0),
        "complete": np.ones(k1 - k0, dtype=bool),
    }
    body.update(over)
    return body


def test_round_trip_keeps_arrays_bit_for_bit():
    body = result_msg(theta=np.random.default_rng(0).normal(size=(3, 2)))
    kind, back = decode(encode("result", body), "result")
    assert kind == "result"
    assert np.array_equal(back["theta"], body["theta"]) and back["theta"].flags.writeable


def test_an_empty_array_of_a_huge_side_is_a_protocol_error_not_a_crash():
    """Found by an attack: shape (0, 2**63 − 1) has 0 elements, so the element count
    passed, and numpy's reshape raised ValueError, which killed every sampler."""
    raw = msgpack.unpackb(encode("result", result_msg()), raw=False)
    raw["theta"] = {"dtype": "<f8", "shape": [0, 2**63 - 1], "data": b""}
    with pytest.raises(ProtocolError, match="shape must be 2 integers in 0"):
        decode(msgpack.packb(raw, use_bin_type=True), "result")


def test_job_spec_round_trip_rebuilds_the_same_job():
    sim = envs.make("mountain-car")
    job = ticket_job(sim, -80.0, SolveSettings(n_dat=7, seed=3, statistic="utility"))
    _, spec = decode(encode("job_spec", job_to_wire("job-x", job)), "job_spec")
    again = job_from_wire(spec)
    a, b = compute_tickets(job, 0, 5), compute_tickets(again, 0, 5)
    assert np.array_equal(a.distance, b.distance) and np.array_equal(a.theta, b.theta)


def test_unknown_simulator_in_a_spec_is_a_protocol_error():
    sim = envs.make("pendulum")
    wire = job_to_wire("job-x", ticket_job(sim, 7.0, SolveSettings(statistic="hoeffding")))
    _, spec = decode(encode("job_spec", wire), "job_spec")
    spec["simulator"] = "os.system"  # a name, never imported
    with pytest.raises(ProtocolError, match=r"unknown simulator 'os\.system'"):
        job_from_wire(spec)


@pytest.mark.parametrize(
    "data,reason",
    [
        (b"\xc1\xff\x00", "malformed"),
        (msgpack.packb([1, 2, 3]), "malformed"),
        (msgpack.packb({"v": 2, "type": "result"}), "version"),
        (msgpack.packb({"v": 1, "type": "pickle"}), "type"),
        (msgpack.packb({"v": 1, "type": "result", "job": "job-1"}), "field"),
    ],
)
def test_garbage_is_refused_with_a_reason(data, reason):
    with pytest.raises(ProtocolError) as err:
        decode(data, "result")
    assert err.value.reason == reason


def test_field_checks():
    bad = [
        result_msg(distance=np.array([0.0, math.nan, 0.0])),  # non-finite
        result_msg(theta=np.ones((2, 2))),  # wrong row count
        result_msg(job="../etc"),  # not a job id
        result_msg(worker="s/*"),  # wildcard in a name
        result_msg(k0=3, k1=3, theta=np.ones((0, 2)), utility=np.zeros(0), distance=np.zeros(0)),
    ]
    for body in bad:
        wire = {k: (encode_array(v) if isinstance(v, np.ndarray) else v) for k, v in body.items()}
        with pytest.raises(ProtocolError):
            decode(msgpack.packb({"v": 1, "type": "result", **wire}), "result")
    wire = {
        k: (encode_array(v) if isinstance(v, np.ndarray) else v) for k, v in result_msg().items()
    }
    wire["theta"]["dtype"] = "|O"
    with pytest.raises(ProtocolError, match="dtype"):
        decode(msgpack.packb({"v": 1, "type": "result", **wire}), "result")
    with pytest.raises(ProtocolError) as err:
        decode(b"\x00" * 100, "result", max_bytes=10)
    assert err.value.reason == "oversize"


@settings(max_examples=2000, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_only_ever_raise_protocol_error(data):
    try:
        kind, _ = decode(data, *SCHEMAS)
    except ProtocolError:
        return
    assert kind in SCHEMAS  # anything accepted is a checked message


json_like = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=10)
    | st.binary(max_size=20),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4),
    max_leaves=20,
)


@settings(max_examples=2000, deadline=None)
@given(
    st.sampled_from(sorted(SCHEMAS)),
    st.dictionaries(
        st.sampled_from(
            [
                "job",
                "worker",
                "lease",
                "k0",
                "k1",
                "theta",
                "utility",
                "distance",
                "complete",
                "status",
                "ticket",
                "simulator",
                "prior",
                "seed",
                "basis",
                "weights",
            ]
        ),
        json_like,
        max_size=8,
    ),
)
def test_structured_garbage_only_ever_raises_protocol_error(kind, body):
    data = msgpack.packb({"v": 1, "type": kind, **body}, use_bin_type=True)
    try:
        decode(data, kind)
    except ProtocolError:
        pass


def test_keys_carry_the_job_and_refuse_unsafe_names():
    assert keys.results("job-1", "s-1") == "abcrl/v1/jobs/job-1/results/s-1"
    assert keys.job_of(keys.results("job-1", "s-1")) == "job-1"
    for bad in ("a/b", "*", "a b", "", "x" * 200):
        with pytest.raises(ValueError, match="key chunk"):
            keys.check_name(bad)
