"""The message schemas of protocol version 1, and their constructors.

Each message type has a schema (see :mod:`abcrl.net.codec`) and, where fields
constrain each other, a cross-check. :func:`decode` applies both.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from abcrl.envs.arith import MAX_LENGTH as FORMULA_LENGTH
from abcrl.limits import (
    MAX_BLOCK,
    MAX_LOGGED_POLICIES,
    MAX_PLAN_TRANSITIONS,
    MAX_SEED,
    MAX_SUMMARY,
    MAX_TICKET_STEPS,
)
from abcrl.lspi import LspiSettings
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
from abcrl.policies import LinearGreedyPolicy, linear_greedy
from abcrl.priors import ALLOWED_DISTRIBUTIONS
from abcrl.statistics import STATISTICS

JOB_ID = r"[A-Za-z0-9_-]{1,64}"
NAME = r"[A-Za-z0-9_.-]{1,128}"
SIMULATOR = r"[A-Za-z0-9_.:-]{1,128}"
#: How a planner's error reply starts when the job's simulator is not allowed there
#: (the coordinator then stops asking it).
PLAN_NOT_ALLOWED = "not allowed:"
#: How a lease error starts when none of the sampler's results ever reached the
#: coordinator (an ACL dropping them, say): the sampler refuses that job, loudly.
RESULTS_LOST = "results lost:"
#: How a lease error starts when the coordinator has seen no liveliness token of the
#: asking sampler (normal for a moment after it starts; an ACL denying it, if it lasts).
UNKNOWN_SAMPLER = "unknown sampler:"
#: Largest θ.
MAX_PARAMS = 256

_job = text(64, JOB_ID)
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
    },
)
_name = text(128, NAME)
_sim = text(128, SIMULATOR)
_count = integer(1, 10**9)
_ticket = integer(0, 2**62)
_seed = integer(0, MAX_SEED)
_gamma = number(0.0, 1.0, open_lo=True, open_hi=True)
_numbers = listof(number(), MAX_PARAMS)


#: The fields of a policy's plain form besides its kind (abcrl.policies' table).
_POLICY_FIELDS: dict[str, Validator] = {
    "n_actions": integer(1, 4096),
    "basis": plain(4096, 3),
    "weights": plain(MAX_SUMMARY, 2),
    "epsilon": number(0.0, 1.0),
    "base": plain(MAX_SUMMARY, 4),
    "params": plain(MAX_SUMMARY),
}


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
        },
        optional={
            "early_rejection": mapping(
                {"epsilon0": number(0.0, open_lo=True), "n_sam": _count},
            ),
            "simulator_config": _sim_config,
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
                },
                optional={  # several logged policies
                    "shares": array("<f8", 1, MAX_SUMMARY),
                    "log_weights": array("<f8", 1, MAX_SUMMARY),
                },
            ),
        },
    ),
    "lease_request": mapping({"job": _job, "worker": _name}),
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
            "theta": array("<f8", 2, MAX_BLOCK * MAX_PARAMS),
            "utility": array("<f8", 1, MAX_BLOCK),
            "distance": array("<f8", 1, MAX_BLOCK),
            # False: stopped early, the distance is a proven lower bound ≥ its ε
            "complete": array("|b1", 1, MAX_BLOCK),
        }
    ),
    "done": mapping({"job": _job, "ticket": integer(-1, 2**62)}),
    "cancel": mapping({"job": _job}),
    "heartbeat": mapping({"worker": _name, "seq": integer(0, 2**62)}),
    "refusal": mapping({"job": _job, "worker": _name, "reason": text(1000)}),
    "plan_request": mapping(
        # deadline: seconds the coordinator waits; the planner stops after that (≤ a day)
        optional={"simulator_config": _sim_config, "deadline": number(0.0, 86_400.0)},
        schema={
            "job": _job,
            "simulator": _sim,
            "theta": array("<f8", 1, MAX_PARAMS),
            "n_rol": integer(1, 10**7),
            "horizon": integer(1, 10**7),
            "seed": _seed,
            # LspiSettings' fields, whatever they are; the planner's LspiSettings checks them
            "lspi": settings(LspiSettings),
        },
    ),
    "plan_reply": mapping(
        {
            "job": _job,
            "basis": mapping(
                {"kind": one_of("rbf"), "low": _numbers, "high": _numbers, "k": integer(1, 64)}
            ),
            "weights": array("<f8", 2, 10**7),
            "iterations": integer(0, 10**6),
            "converged": boolean(),
        }
    ),
    "policy": mapping(
        {
            "job": _job,
            "ticket": _ticket,
            "basis": mapping(
                {"kind": one_of("rbf"), "low": _numbers, "high": _numbers, "k": integer(1, 64)}
            ),
            "weights": array("<f8", 2, 10**7),
        }
    ),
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


def policy_fields(policy: LinearGreedyPolicy) -> dict[str, Any]:
    """The fields a plan reply and a published policy carry: :meth:`Policy.to_dict`'s, the
    weights as a binary array (bit for bit) and no kind (on the wire it is always linear-greedy)."""
    d = policy.to_dict()
    return {"basis": d["basis"], "weights": np.asarray(d["weights"], dtype="<f8")}


def policy_of(msg: Mapping[str, Any]) -> LinearGreedyPolicy:
    """The inverse of :func:`policy_fields` (ValueError)."""
    return linear_greedy(msg["basis"], msg["weights"])


def _check_basis(m: dict) -> None:
    b = m["basis"]
    if len(b["low"]) != len(b["high"]) or not all(
        lo < hi for lo, hi in zip(b["low"], b["high"], strict=True)
    ):
        raise _fail("basis", "low and high must have equal length with low < high")
    if m["weights"].shape[1] != 1 + b["k"] ** len(b["low"]):
        raise _fail("weights", "column count does not match the basis")


_CROSS = {
    "result": _check_result,
    "lease": _check_lease,
    "job_spec": _check_job_spec,
    "plan_request": _check_plan_request,
    "plan_reply": _check_basis,
    "policy": _check_basis,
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
