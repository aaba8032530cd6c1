"""zenoh configuration and session helpers.

Clients connect to explicit endpoints with multicast scouting off; everything
that matters is sent RELIABLE with congestion control BLOCK (DROP loses data
even on loopback, docs/algorithm.md#transport-notes). Sessions are always ``with``-managed.
"""

from __future__ import annotations

import json
from pathlib import Path

import zenoh

from abcrl.limits import MAX_ZENOH_MESSAGE_BYTES

#: Workers use a short transport lease so that a dead link is noticed in ~2 s.
WORKER_LEASE_MS = 3000
BLOCK = zenoh.CongestionControl.BLOCK
RELIABLE = zenoh.Reliability.RELIABLE


class ConnectError(RuntimeError):
    """The session could not reach any endpoint."""


def _base(config_file: str | None) -> zenoh.Config:
    if config_file:
        path = Path(config_file)
        if not path.is_file():
            raise ConnectError(f"zenoh config file {config_file!r} does not exist")
        conf = zenoh.Config.from_file(str(path))
    else:
        conf = zenoh.Config()
    _cap_receive_size(conf)
    return conf


def _cap_receive_size(conf: zenoh.Config) -> None:
    """zenoh drops a message over the protocol's maximum before reassembling it.

    Its default accepts 1 GiB, which a role would hold in memory before the
    codec's size check could refuse it. A stricter value in a config file stays.
    """
    key = "transport/link/rx/max_message_size"
    limit = min(int(json.loads(conf.get_json(key))), MAX_ZENOH_MESSAGE_BYTES)
    conf.insert_json5(key, str(limit))


def client_config(
    connect: list[str], *, config_file: str | None = None, lease_ms: int | None = WORKER_LEASE_MS
) -> zenoh.Config:
    conf = _base(config_file)
    conf.insert_json5("mode", json.dumps("client"))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if lease_ms is not None:
        conf.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    return conf


def router_config(listen: list[str], *, config_file: str | None = None) -> zenoh.Config:
    conf = _base(config_file)
    conf.insert_json5("mode", json.dumps("router"))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def open_session(conf: zenoh.Config, what: str) -> zenoh.Session:
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        raise ConnectError(
            f"cannot open a zenoh session to {what}: {str(exc).split(' at ')[0]}"
        ) from None


def publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    return session.declare_publisher(key, congestion_control=BLOCK, reliability=RELIABLE)


def put(session: zenoh.Session, key: str, payload: bytes) -> None:
    session.put(key, payload, congestion_control=BLOCK)


def payload_bytes(obj) -> bytes:
    """The payload of a sample or query as bytes (empty when there is none)."""
    p = obj.payload
    return b"" if p is None else p.to_bytes()
