"""A hostile zenoh client: floods every key the services listen on with garbage.

    python tests/flood.py ENDPOINT JOB_ID SECONDS [ROUNDS]

What it sends, round after round, on the job's keys (spec and lease queries,
results, done, heartbeats, the planner's plan queryable, the policy key):
random bytes, truncated msgpack, wrong versions, wrong types, NaN/inf arrays,
an oversized payload, forged results for tickets never leased and results
for another job. It never sends a well-formed message that a role would
rightly obey (a valid ``done``, say): keeping those out is access control's
job (deploy/tls). It goes on for SECONDS and at least ROUNDS rounds (default 0), so
that a slow machine sends as much as a fast one. Prints how many messages it sent.
"""

from __future__ import annotations

import os
import sys
import time

import msgpack
import numpy as np
import zenoh

from abcrl.limits import MAX_MESSAGE_BYTES
from abcrl.net import keys
from abcrl.net.codec import encode_array
from abcrl.net.messages import encode, spec_digest
from abcrl.net.session import client_config, payload_bytes, put


def _packed(kind: str, body: dict, version: int = 1) -> bytes:
    wire = {k: (encode_array(v) if isinstance(v, np.ndarray) else v) for k, v in body.items()}
    return msgpack.packb({"v": version, "type": kind, **wire}, use_bin_type=True)


#: The digest of the job's spec, as a sampler that fetched it would say (main sets it).
SPEC = ["0" * 32]


def result(job: str, worker: str, lease: int, k0: int, k1: int, **over) -> dict:
    n = k1 - k0
    body = {
        "job": job,
        "lease": lease,
        "worker": worker,
        "k0": k0,
        "k1": k1,
        "spec": SPEC[0],
        "theta": np.ones((n, 7)),
        "utility": np.full(n, -80.0),
        "distance": np.zeros(n),  # "accept me": the lowest tickets, distance 0
        "complete": np.ones(n, dtype=bool),
    }
    body.update(over)
    return body


def garbage(job: str, rng: np.random.Generator) -> list[bytes]:
    valid = encode("result", result(job, "intruder", 1, 0, 4))
    return [
        rng.bytes(int(rng.integers(1, 400))),  # random bytes
        valid[: int(rng.integers(1, len(valid)))],  # truncated msgpack
        _packed("result", result(job, "intruder", 1, 0, 4), version=2),  # wrong version
        _packed("pickle", {"job": job}),  # wrong type
        _packed("result", result(job, "intruder", "one", 0, 4)),  # wrong field type
        _packed("result", result(job, "intruder", 1, 0, 4, distance=np.full(4, np.nan))),
        _packed("result", result(job, "intruder", 1, 0, 4, utility=np.full(4, np.inf))),
        _packed("heartbeat", {"worker": ["s-1"], "seq": -1}),
        _packed("done", {"job": job, "ticket": "all"}),
    ]


def main() -> None:
    endpoint, job, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
    rounds = int(sys.argv[4]) if len(sys.argv) > 4 else 0
    rng = np.random.default_rng(int.from_bytes(os.urandom(4), "little"))
    other = "job-000000000000"
    oversized = b"\x00" * (MAX_MESSAGE_BYTES + 1)
    sent = 0
    conf = client_config([endpoint], lease_ms=None)
    with zenoh.open(conf) as s:
        for reply in s.get(keys.spec(job), timeout=10.0):  # the real one, as a sampler asks
            if reply.ok is not None:
                SPEC[0] = spec_digest(payload_bytes(reply.ok))
                break
        forged = [
            # tickets never leased (lease ids far beyond any issued), under a real-looking name
            encode("result", result(job, "intruder", 10**9, 0, 4)),
            # another job's results, on this job's key and on its own
            encode("result", result(other, "intruder", 1, 0, 4)),
            # tickets of another spec (one some other session answered the query with)
            encode("result", result(job, "intruder", 1, 0, 4, spec="f" * 32)),
        ]
        token = s.liveliness().declare_token(keys.alive("job", "job-fakefakefake"))
        puts = [
            keys.results(job, "intruder"),
            keys.results(job, "s-a"),  # under a real sampler's name
            keys.done(job),
            keys.done(other),
            keys.heartbeat("sampler", "s-a"),
            keys.policy(job),
        ]
        queries = [keys.spec(job), keys.lease(job), keys.plan("p", job)]
        deadline = time.monotonic() + seconds
        next_oversized = 0.0  # once a second: one alone can be lost behind a full inbox
        done_rounds = 0
        while time.monotonic() < deadline or done_rounds < rounds:
            done_rounds += 1
            if time.monotonic() >= next_oversized:
                # With congestion control BLOCK, as the services send: under the default
                # (DROP) zenoh drops a 16 MiB message (257 fragments) whenever the link to
                # the coordinator is congested, and on a loaded machine all were lost. The
                # first goes out before any garbage, so no full inbox can refuse it either.
                put(s, keys.results(job, "intruder"), oversized)
                sent += 1
                next_oversized = time.monotonic() + 1.0
            for payload in [*garbage(job, rng), *forged]:
                for key in puts:
                    s.put(key, payload)
                for key in queries:
                    s.get(key, handler=lambda _reply: None, payload=payload, timeout=1.0)
                sent += len(puts) + len(queries)
            s.put(keys.results(other, "intruder"), forged[1])
            sent += 1
            time.sleep(0.005)
        token.undeclare()
    print(sent)


if __name__ == "__main__":
    main()
