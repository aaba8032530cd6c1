"""The message schemas of protocol version 1, and their constructors.

Each message type has a schema (see :mod:`abcrl.net.codec`) and, where fields
constrain each other, a cross-check. :func:`decode` applies both.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from typing import Any

import numpy as np

from abcrl.allow import MODULE
from abcrl.envs.arith import MAX_LENGTH as FORMULA_LENGTH
from abcrl.forest import MAX_FOREST_NODES, MAX_TREES
from abcrl.fqi import FqiSettings
from abcrl.grid import MAX_GRID_DIM
from abcrl.kernels.engine import ENGINES
from abcrl.limits import (
    MAX_BLOCK,
    MAX_GRID_TABLE,
    MAX_LOGGED_POLICIES,
    MAX_LOGGED_VALUES,
    MAX_PLAN_MODELS,
    MAX_PLAN_TRANSITIONS,
    MAX_SEED,
    MAX_SUMMARY,
    MAX_TICKET_STEPS,
)
from abcrl.lspi import LspiSettings
from abcrl.net import keys
from abcrl.net.codec import (
    ProtocolError,
    Validator,
    _fail,
    array,
    boolean,
    encode_array,
    integer,
    listof,
    mapping,
    number,
    one_of,
    pack,
    plain,
    settings,
    str_map,
    str_to_number,
    text,
    unpack,
)
from abcrl.planning import PLANNERS
from abcrl.policies import (
    ForestGreedyPolicy,
    GridGreedyPolicy,
    LinearGreedyPolicy,
    PlannedPolicy,
    Policy,
    policy_from_dict,
)
from abcrl.priors import ALLOWED_DISTRIBUTIONS
from abcrl.proposal import MAX_KERNEL_VALUES, MAX_POPULATION
from abcrl.statistics import MAX_FEATURE_STRIDE, STATISTICS
from abcrl.value_iteration import GridSettings

JOB_ID = keys.JOB_ID  # optionally under its coordinator's name: NAME~job-…
NAME = r"[A-Za-z0-9_.-]{1,128}"
SIMULATOR = r"[A-Za-z0-9_.:/-]{1,128}"  # gymnasium ids have namespaces: ALE/Pong-v5
#: How a planner's error reply starts when the job's simulator is not allowed there
#: (the coordinator then stops asking it).
PLAN_NOT_ALLOWED = "not allowed:"
#: How it starts when the simulator (or a policy) failed in the plan: every planner
#: would fail alike, so the coordinator stops asking it, as for ``not allowed``.
PLAN_SIMULATOR_FAILED = "simulator failed:"
#: How a lease error starts when none of the sampler's results ever reached the
#: coordinator (an ACL dropping them, say): the sampler refuses that job, loudly.
RESULTS_LOST = "results lost:"
#: How a lease error starts when the coordinator has seen no liveliness token of the
#: asking sampler (normal for a moment after it starts; an ACL denying it, if it lasts).
UNKNOWN_SAMPLER = "unknown sampler:"
#: Largest θ.
MAX_PARAMS = 256


def spec_digest(spec: bytes) -> str:
    """What a result says of the job spec (encoded) its tickets were computed from."""
    return hashlib.sha256(spec).hexdigest()[:32]


#: 32 hex digits: a spec_digest, a plan nonce.
_hex32 = text(32, r"[0-9a-f]{32}")
_job = text(193, JOB_ID)
#: A gymnasium simulator's configuration: attribute names and plain numbers only.
_sim_config = mapping(
    {
        "params": listof(text(128, r"[A-Za-z_][A-Za-z0-9_]{0,127}"), 256),
        "theta_star": listof(number(), 256),
        "low": listof(number(), 256),
        "high": listof(number(), 256),
        "reward_range": listof(number(), 2),
    },
    optional={
        "state_names": listof(text(128, r"[A-Za-z_][A-Za-z0-9_]{0,127}"), 256),
        "derive": str_map(text(FORMULA_LENGTH), 64),
        "vector": boolean(),
        # the user's module that registers the environment (a worker's allow list judges it)
        "module": text(128, MODULE),
    },
)
_name = text(128, NAME)
_sim = text(128, SIMULATOR)
_count = integer(1, 10**9)
_ticket = integer(0, 2**62)
_seed = integer(0, MAX_SEED)
#: abcrl.code_id: which code computes the numbers
_code = text(64, r"[0-9a-f]{1,64}")
_gamma = number(0.0, 1.0, open_lo=True, open_hi=True)
_numbers = listof(number(), MAX_PARAMS)


_grid = mapping(
    {
        "low": listof(number(), MAX_GRID_DIM),
        "high": listof(number(), MAX_GRID_DIM),
        "cells": integer(2, MAX_GRID_TABLE),
    }
)

#: The fields of a policy's plain form besides its kind (abcrl.policies' table).
_POLICY_FIELDS: dict[str, Validator] = {
    "n_actions": integer(1, 4096),
    "basis": plain(4096, 3),
    "weights": plain(MAX_SUMMARY, 2),
    "epsilon": number(0.0, 1.0),
    "base": plain(MAX_LOGGED_VALUES, 4),
    "params": plain(MAX_SUMMARY),
    "grid": _grid,
    "q": plain(MAX_LOGGED_VALUES, 2),
    "forest": plain(MAX_LOGGED_VALUES, 3),
}

_basis = mapping({"kind": one_of("rbf"), "low": _numbers, "high": _numbers, "k": integer(1, 64)})
_forest = mapping(
    {
        "inputs": integer(2, 1 << 12),  # state dimensions + the action
        "roots": listof(integer(0, MAX_FOREST_NODES - 1), MAX_TREES),
        "n_actions": integer(1, 4096),
    }
)
#: A planned policy on the wire: LSPI's basis and weights, value iteration's grid and q
#: table, or FQI's forest and its nodes, the arrays binary (bit for bit); exactly one
#: pair (checked by _check_policy).
_PLANNED = {
    "basis": _basis,
    "weights": array("<f8", 2, 10**7),
    "grid": _grid,
    "q": array("<f8", 2, MAX_GRID_TABLE),
    "forest": _forest,
    "nodes": array("<f8", 2, 3 * MAX_FOREST_NODES),
}
_PAIRS = (("basis", "weights"), ("grid", "q"), ("forest", "nodes"))


def _prior(v: Any, path: str) -> dict:
    kind = v.get("kind") if isinstance(v, dict) else None
    if kind == "box":
        return mapping(
            {
                "kind": one_of("box"),
                "names": listof(_name, MAX_PARAMS),
                "low": _numbers,
                "high": _numbers,
            }
        )(v, path)
    if kind == "independent":
        param = mapping(
            {
                "name": _name,
                "dist": one_of(*ALLOWED_DISTRIBUTIONS, "normal"),
                "args": str_to_number(),
            }
        )
        return mapping({"kind": one_of("independent"), "params": listof(param, MAX_PARAMS)})(
            v, path
        )
    raise _fail(path, "prior kind must be box or independent")


SCHEMAS: dict[str, Validator] = {
    "job_spec": mapping(
        {
            "job": _job,
            "simulator": _sim,
            "prior": _prior,
            "logged": listof(
                mapping(
                    {
                        # a policy as Policy.to_dict writes it; policy_from_dict checks it
                        "policy": mapping({"kind": text(256)}, optional=_POLICY_FIELDS),
                        "n_dat": _count,
                        "data_utility": number(),
                        "n_trj": _count,
                    }
                ),
                MAX_LOGGED_POLICIES,
            ),
            "statistic": mapping(
                {
                    "name": one_of(*STATISTICS),
                    "delta": number(0.0, 1.0, open_lo=True, open_hi=True),
                    "u_range": number(0.0),
                }
            ),
            "n_trj": integer(1, 10**6),
            "horizon": integer(1, 10**7),
            "gamma": _gamma,
            "seed": _seed,
            "geometric": boolean(),
            "engine": one_of(*ENGINES),
            "code": _code,
        },
        optional={
            "early_rejection": mapping(
                {"epsilon0": number(0.0, open_lo=True), "n_sam": _count},
            ),
            "simulator_config": _sim_config,
            # ABC-SMC's generation g ≥ 1 (abcrl.proposal checks the shapes and values)
            "proposal": mapping(
                {
                    "generation": integer(1, 1 << 20),
                    "theta": array("<f8", 2, MAX_POPULATION * MAX_PARAMS),
                    "weights": array("<f8", 1, MAX_POPULATION),
                    "chol": array("<f8", 3, MAX_KERNEL_VALUES),
                }
            ),
            "features": mapping(
                {
                    "basis": mapping(
                        {
                            "kind": one_of("rbf"),
                            "low": _numbers,
                            "high": _numbers,
                            "k": integer(1, 64),
                        }
                    ),
                    "data": array("<f8", 1, MAX_SUMMARY),
                    "weights": array("<f8", 1, MAX_SUMMARY),
                    "ends": boolean(),
                    "stride": integer(1, MAX_FEATURE_STRIDE),
                },
                optional={  # several logged policies
                    "shares": array("<f8", 1, MAX_SUMMARY),
                    "log_weights": array("<f8", 1, MAX_SUMMARY),
                },
            ),
        },
    ),
    # sent: result messages the sampler has published to this job so far.
    "lease_request": mapping({"job": _job, "worker": _name, "sent": integer(0, 2**62)}),
    "lease": mapping(
        {
            "job": _job,
            "status": one_of("lease", "wait", "done"),
            "lease": integer(0, 2**62),
            "k0": _ticket,
            "k1": _ticket,
        }
    ),
    "result": mapping(
        {
            "job": _job,
            "lease": integer(0, 2**62),
            "worker": _name,
            "k0": _ticket,
            "k1": _ticket,
            # spec_digest of the job spec the tickets were computed from: a spec answered
            # by anyone but the job's coordinator gives results it drops
            "spec": _hex32,
            "theta": array("<f8", 2, MAX_BLOCK * MAX_PARAMS),
            "utility": array("<f8", 1, MAX_BLOCK),
            "distance": array("<f8", 1, MAX_BLOCK),
            # False: stopped early, the distance is a proven lower bound ≥ its ε
            "complete": array("|b1", 1, MAX_BLOCK),
        }
    ),
    "done": mapping({"job": _job, "ticket": integer(-1, 2**62)}),
    # nonce: the plan requests' (only their coordinator and planner see them), so that
    # no one else's cancel stops a plan
    "cancel": mapping({"job": _job, "nonce": _hex32}),
    "heartbeat": mapping({"worker": _name, "seq": integer(0, 2**62)}),
    # blame "job": the job's own simulator, policy or data failed, and every worker would
    # fail alike (``run`` exits 2, as ``solve`` does); absent: this worker's allow list,
    # code or link (another worker may take the job)
    "refusal": mapping(
        {"job": _job, "worker": _name, "reason": text(1000)},
        optional={"blame": one_of("job")},
    ),
    "plan_request": mapping(
        # deadline: seconds the coordinator waits; the planner stops after that (≤ a day)
        optional={
            "simulator_config": _sim_config,
            "deadline": number(0.0, 86_400.0),
            # absent: lspi (a coordinator from before planners were a choice)
            "planner": one_of(*PLANNERS),
            "grid": settings(GridSettings),
            "fqi": settings(FqiSettings),
            # --plan-models K > 1: the K models to pool, theta first
            "models": array("<f8", 2, MAX_PLAN_MODELS * MAX_PARAMS),
        },
        schema={
            "job": _job,
            "simulator": _sim,
            "theta": array("<f8", 1, MAX_PARAMS),
            "n_rol": integer(1, 10**7),
            "horizon": integer(1, 10**7),
            "seed": _seed,
            # LspiSettings' fields, whatever they are; the planner's LspiSettings checks them
            "lspi": settings(LspiSettings),
            "code": _code,
            "nonce": _hex32,
        },
    ),
    "plan_reply": mapping(
        {"job": _job, "iterations": integer(0, 10**6), "converged": boolean()},
        optional=_PLANNED,
    ),
    "policy": mapping({"job": _job, "ticket": _ticket}, optional=_PLANNED),
}


def _check_result(m: dict) -> None:
    n = m["k1"] - m["k0"]
    if n < 1 or n > MAX_BLOCK:
        raise _fail("result", f"ticket range [{m['k0']}, {m['k1']}) is empty or too long")
    if any(m[f].shape[0] != n for f in ("theta", "utility", "distance", "complete")):
        raise _fail("result", f"arrays do not have {n} rows")


def _check_lease(m: dict) -> None:
    if m["status"] == "lease" and not 0 < m["k1"] - m["k0"] <= MAX_BLOCK:
        raise _fail("lease", f"ticket range [{m['k0']}, {m['k1']}) is empty or too long")


def _check_job_spec(m: dict) -> None:
    _check_box(m, "prior")
    if m["n_trj"] * m["horizon"] > MAX_TICKET_STEPS:
        raise _fail(
            "job_spec",
            f"N_trj × H = {m['n_trj'] * m['horizon']:,} exceeds the limit of {MAX_TICKET_STEPS:,}",
        )


def _check_plan_request(m: dict) -> None:
    models = m.get("models")
    if models is not None:
        if not 2 <= models.shape[0] <= MAX_PLAN_MODELS:
            raise _fail("models", f"{models.shape[0]} rows: must be 2 … {MAX_PLAN_MODELS}")
        if models.shape[1] != m["theta"].size:
            raise _fail("models", f"rows of {models.shape[1]}: must be θ's length")
        if models[0].tobytes() != m["theta"].tobytes():
            raise _fail("models", "the first row must be θ itself")
    if m["n_rol"] * m["horizon"] > MAX_PLAN_TRANSITIONS:
        raise _fail(
            "plan_request",
            f"N_rol × H = {m['n_rol'] * m['horizon']:,} exceeds the limit of "
            f"{MAX_PLAN_TRANSITIONS:,}",
        )


def _check_box(m: dict, key: str) -> None:
    p = m[key]
    if p.get("kind") == "box" and not len(p["low"]) == len(p["high"]) == len(p["names"]):
        raise _fail(key, "low, high and names differ in length")


def policy_fields(policy: Policy) -> dict[str, Any]:
    """The fields a plan reply and a published policy carry: :meth:`Policy.to_dict`'s, the
    table as a binary array (bit for bit) and no kind (the fields say it)."""
    if isinstance(policy, LinearGreedyPolicy):
        return {"basis": policy.basis.to_dict(), "weights": policy.weights.astype("<f8")}
    if isinstance(policy, GridGreedyPolicy):
        return {"grid": policy.grid.to_dict(), "q": policy.q.astype("<f8")}
    if isinstance(policy, ForestGreedyPolicy):
        f = policy.forest
        forest = {"inputs": f.inputs, "roots": f.roots.tolist(), "n_actions": policy.n_actions}
        return {"forest": forest, "nodes": f.nodes.astype("<f8")}
    raise TypeError(f"a planned policy is linear-, grid- or forest-greedy, not {type(policy)}")


def policy_of(msg: Mapping[str, Any]) -> PlannedPolicy:
    """The inverse of :func:`policy_fields` (ValueError)."""
    if "basis" in msg:
        d = {"kind": "linear-greedy", "basis": msg["basis"], "weights": msg["weights"]}
    elif "grid" in msg:
        d = {"kind": "grid-greedy", "grid": msg["grid"], "q": msg["q"]}
    else:
        f = msg["forest"]
        forest = {"inputs": f["inputs"], "roots": f["roots"], "nodes": msg["nodes"]}
        d = {"kind": "forest-greedy", "n_actions": f["n_actions"], "forest": forest}
    return policy_from_dict(d)  # type: ignore[return-value]


def _check_policy(m: dict) -> None:
    pairs = [pair for pair in _PAIRS if set(pair) & set(m)]
    if len(pairs) != 1 or not set(pairs[0]) <= set(m):
        raise _fail(
            "policy", "needs basis and weights, grid and q, or forest and nodes (one pair)"
        )
    if pairs[0] == ("forest", "nodes"):
        if m["nodes"].shape[1] != 3:
            raise _fail("nodes", "a forest's nodes have 3 columns: feature, split, child")
        return
    box = m[pairs[0][0]]
    if len(box["low"]) != len(box["high"]) or not all(
        lo < hi for lo, hi in zip(box["low"], box["high"], strict=True)
    ):
        raise _fail(pairs[0][0], "low and high must have equal length with low < high")
    if pairs[0] == ("basis", "weights"):
        if m["weights"].shape[1] != 1 + box["k"] ** len(box["low"]):
            raise _fail("weights", "column count does not match the basis")
    elif m["q"].shape[1] != box["cells"] ** len(box["low"]):
        raise _fail("q", "column count does not match the grid")


_CROSS = {
    "result": _check_result,
    "lease": _check_lease,
    "job_spec": _check_job_spec,
    "plan_request": _check_plan_request,
    "plan_reply": _check_policy,
    "policy": _check_policy,
}


def decode(data: bytes, *kinds: str, max_bytes: int | None = None) -> tuple[str, dict]:
    """Decode and validate a message of one of ``kinds``; raises :class:`ProtocolError`."""
    schemas = {k: SCHEMAS[k] for k in kinds}
    kind, body = (
        unpack(data, schemas) if max_bytes is None else unpack(data, schemas, max_bytes=max_bytes)
    )
    cross = _CROSS.get(kind)
    if cross is not None:
        cross(body)
    return kind, body


def encode(kind: str, body: Mapping[str, Any]) -> bytes:
    """Encode a message, arrays included; validated on the way out too (cheap, catches bugs)."""
    wire = {k: (encode_array(v) if isinstance(v, np.ndarray) else v) for k, v in body.items()}
    data = pack(kind, wire)
    decode(data, kind)
    return data


__all__ = ["SCHEMAS", "ProtocolError", "decode", "encode"]
