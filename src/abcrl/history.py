"""Logged histories put together: the episodes of several policies as one log.

A log grows by appending episodes, each with the policy that produced it (the
online loop appends each round's). Policies are told apart by their plain
data (:meth:`abcrl.policies.Policy.to_dict`), so the same policy logged twice
stays one policy of the joined log.
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import numpy as np

from abcrl.rollout import Episodes, Transitions


def policy_key(policy) -> str:
    """A policy's identity: its plain data as canonical JSON."""
    return json.dumps(policy.to_dict(), sort_keys=True)


def join(parts: Sequence[Episodes]) -> Episodes:
    """The episodes of ``parts`` in order, as one history (each must say its policies and
    carry its transitions); a policy in several parts is listed once."""
    if not parts:
        raise ValueError("nothing to join")
    keys: dict[str, int] = {}
    policies: list = []
    index, transitions, offset = [], [], 0
    for part in parts:
        if part.transitions is None or not part.policies or part.policy is None:
            raise ValueError("joined histories need recorded episodes with their policies")
        local = []
        for pol in part.policies:
            key = policy_key(pol)
            if key not in keys:
                keys[key] = len(policies)
                policies.append(pol)
            local.append(keys[key])
        index.append(np.asarray(local, dtype=np.int64)[part.policy])
        tr = part.transitions
        transitions.append(
            Transitions(
                tr.state, tr.action, tr.reward, tr.next_state, tr.terminal, tr.episode + offset
            )
        )
        offset += part.utility.size
    return Episodes(
        utility=np.concatenate([p.utility for p in parts]),
        length=np.concatenate([p.length for p in parts]),
        terminated=np.concatenate([p.terminated for p in parts]),
        transitions=Transitions.concat(transitions),
        policies=tuple(policies),
        policy=np.concatenate(index),
    )
