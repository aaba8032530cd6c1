"""Hostile input: the decoder under mutation, and a live job under a flood of garbage."""

from __future__ import annotations

import copy
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cluster import LONG_JOB, same_answer, solve
from hypothesis import given, settings
from hypothesis import strategies as st
from test_net import json_like, result_msg

from abcrl import envs
from abcrl.basis import RBFBasis
from abcrl.code_id import code_id
from abcrl.net.codec import ProtocolError, encode_array
from abcrl.net.jobspec import job_to_wire
from abcrl.net.messages import SCHEMAS, decode
from abcrl.sequential import SolveSettings, ticket_job

FLOOD = Path(__file__).with_name("flood.py")


def valid_messages() -> dict[str, dict]:
    """One well-formed message of every kind (a new kind must be added here)."""
    job = ticket_job(envs.make("pendulum"), 7.0, SolveSettings(n_dat=5, statistic="hoeffding"))
    basis = RBFBasis(np.array([-1.6, -1.5]), np.array([1.6, 1.5]), 4)
    lspi = {"gamma": 0.99, "max_iterations": 25, "tolerance": 1e-6, "ridge": 1e-6}
    return {
        "job_spec": job_to_wire("job-1", job),
        "lease_request": {"job": "job-1", "worker": "s-1", "sent": 0},
        "lease": {"job": "job-1", "status": "lease", "lease": 1, "k0": 0, "k1": 3},
        "result": result_msg(),
        "done": {"job": "job-1", "ticket": 5},
        "cancel": {"job": "job-1", "nonce": "0" * 32},
        "heartbeat": {"worker": "s-1", "seq": 3},
        "refusal": {"job": "job-1", "worker": "s-1", "reason": "simulator 'x:Y' is not allowed"},
        "plan_request": {
            "job": "job-1",
            "simulator": "pendulum",
            "theta": np.ones(6),
            "n_rol": 10,
            "horizon": 20,
            "seed": 1,
            "lspi": {**lspi, "rbf_per_dim": 4, "select_episodes": 0},
            "code": code_id(),
            "nonce": "0" * 32,
        },
        "plan_reply": {
            "job": "job-1",
            "basis": basis.to_dict(),
            "weights": np.zeros((3, 17)),
            "iterations": 3,
            "converged": True,
        },
        "policy": {
            "job": "job-1",
            "ticket": 2,
            "basis": basis.to_dict(),
            "weights": np.ones((3, 17)),
        },
    }


def to_wire(body: dict) -> dict:
    return {k: (encode_array(v) if isinstance(v, np.ndarray) else v) for k, v in body.items()}


def test_every_message_kind_has_a_valid_example():
    examples = valid_messages()
    assert set(examples) == set(SCHEMAS)
    for kind, body in examples.items():
        import msgpack

        decode(msgpack.packb({"v": 1, "type": kind, **to_wire(body)}), kind)


def holds_the_schema(kind: str, m: dict) -> None:
    """What any accepted message must satisfy, checked independently of the decoder."""

    def walk(v, path):
        if isinstance(v, float):
            assert math.isfinite(v), path
        elif isinstance(v, np.ndarray):
            assert v.dtype in (np.float64, np.int64, np.bool_), path
            if v.dtype == np.float64:
                assert np.all(np.isfinite(v)), path
        elif isinstance(v, str):
            assert len(v) <= 256 and "*" not in v and "/" not in v, path
        elif isinstance(v, dict):
            for k, x in v.items():
                walk(x, f"{path}.{k}")
        elif isinstance(v, list):
            for i, x in enumerate(v):
                walk(x, f"{path}[{i}]")
        else:
            assert isinstance(v, (bool, int)) and -(2**63) <= v < 2**64, path

    walk(m, kind)
    if kind == "result":
        n = m["k1"] - m["k0"]
        assert n >= 1
        assert m["theta"].ndim == 2 and m["theta"].shape[0] == n
        for f in ("utility", "distance", "complete"):
            assert m[f].shape == (n,), f
    if kind == "lease" and m["status"] == "lease":
        assert m["k0"] < m["k1"]
    if kind in ("plan_reply", "policy"):
        b = m["basis"]
        assert len(b["low"]) == len(b["high"]) and all(
            lo < hi for lo, hi in zip(b["low"], b["high"], strict=True)
        )
        assert m["weights"].shape[1] == 1 + b["k"] ** len(b["low"])


def _whole_doubles(data) -> bool:
    return isinstance(data, bytes) and len(data) >= 8 and len(data) % 8 == 0


mutation = st.one_of(
    st.tuples(st.just("replace"), json_like),
    st.tuples(st.just("delete"), st.none()),
    st.tuples(st.just("array"), st.binary(max_size=64)),
    st.tuples(st.just("shape"), st.lists(st.integers(-2, 70), max_size=3)),
    st.tuples(st.just("special"), st.sampled_from([math.nan, math.inf, -math.inf, 2**70, -1])),
    # same length, poisoned values: NaN/inf where finite numbers belong
    st.tuples(st.just("poison"), st.sampled_from([math.nan, math.inf, -math.inf])),
)


@settings(max_examples=3000, deadline=None)
@given(st.sampled_from(sorted(SCHEMAS)), st.data(), st.lists(mutation, min_size=1, max_size=3))
def test_a_mutated_message_is_refused_with_the_typed_error_or_holds_the_schema(kind, data, muts):
    import msgpack

    wire = to_wire(copy.deepcopy(valid_messages()[kind]))
    for op, arg in muts:
        # pick a field, possibly one level down
        key = data.draw(st.sampled_from(sorted(wire)))
        target = wire
        if isinstance(wire[key], dict) and wire[key] and data.draw(st.booleans()):
            target, key = wire[key], data.draw(st.sampled_from(sorted(wire[key])))
        if op == "replace":
            target[key] = arg
        elif op == "delete":
            target.pop(key)
        elif op == "special":
            target[key] = arg
        elif isinstance(target.get(key), dict) and "data" in target[key]:
            arr = target[key]
            if op == "array":
                arr["data"] = arg
            elif op == "poison" and arr["dtype"] == "<f8" and _whole_doubles(arr["data"]):
                values = np.frombuffer(arr["data"], "<f8").copy()
                values[data.draw(st.integers(0, values.size - 1))] = arg
                arr["data"] = values.tobytes()
            elif op == "shape":
                arr["shape"] = arg
        if not wire:
            break
    try:
        packed = msgpack.packb({"v": 1, "type": kind, **wire}, use_bin_type=True)
    except (TypeError, ValueError, OverflowError):  # not even msgpack-able: nothing to send
        return
    try:
        _, msg = decode(packed, kind)
    except ProtocolError as exc:
        assert exc.reason in ProtocolError.REASONS
        return
    holds_the_schema(kind, msg)


def test_a_flood_of_garbage_on_every_key_changes_nothing(cluster):
    a, b = cluster.sampler("s-a"), cluster.sampler("s-b")
    planner = cluster.planner("p")
    run = cluster.run(LONG_JOB)
    job_id = run.job_id()
    flood = subprocess.run(
        # 3 s and at least 40 rounds (~6 malformed messages each for the coordinator):
        # on a busy machine 3 s alone were 15 rounds, 90 of them
        [sys.executable, str(FLOOD), cluster.endpoint, job_id, "3", "40"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert flood.returncode == 0, flood.stderr
    assert int(flood.stdout) > 1000
    result = run.json()
    same_answer(result, solve(LONG_JOB))
    for proc in (a, b, planner, cluster.router):
        assert proc.p.poll() is None, f"{proc.label} died"
    dropped = result["dropped"]
    for reason in ("oversize", "malformed", "version", "type", "field", "lease", "job", "spec"):
        assert dropped.get(reason, 0) >= 1, (reason, dropped)
    # Logged once per reason per 10 s, however many there were.
    for reason, count in dropped.items():
        lines = sum(f"dropped a message ({reason})" in x for x in run.lines)
        assert 1 <= lines <= 2, (reason, count, lines)
    assert dropped["malformed"] > 100
    # The samplers and the planner refused theirs too (done, plan), and say so.
    for proc in (a, planner):
        assert any("dropped a message (malformed)" in x for x in proc.lines), proc.label


@pytest.fixture
def cluster(tmp_path):
    from cluster import Cluster

    c = Cluster(tmp_path)
    yield c
    c.stop()
