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
from abcrl.net import keys

#: Workers use a short transport lease so that a dead link is noticed in ~2 s.
WORKER_LEASE_MS = 3000
BLOCK = zenoh.CongestionControl.BLOCK
RELIABLE = zenoh.Reliability.RELIABLE


class ConnectError(RuntimeError):
    """The session could not reach any endpoint."""


class ConfigError(ValueError):
    """An endpoint or a zenoh config file that zenoh refuses (a usage error: exit 2)."""


def _zenoh_says(exc: zenoh.ZError) -> str:
    """zenoh's error on one line: a JSON5 parser's position and message, no source location."""
    lines = [ln.strip() for ln in str(exc).strip().splitlines()]
    where = lines[0].lstrip("-> ").strip() if lines and lines[0].startswith("-->") else ""
    said = next((ln[1:].strip() for ln in lines if ln.startswith("=")), lines[-1] if lines else "")
    said = said.split(" at /")[0]
    return (f"line:column {where}: {said}" if where else said)[:300]


#: The field of a zenoh config's ``metadata`` that names its holder (deploy/tls/make_tls.py
#: writes it into every identity's config): a coordinator's job ids go under that name.
NAME_METADATA = "abcrl_name"


def config_owner(conf: zenoh.Config) -> str | None:
    """The name a coordinator's job ids go under (abcrl.net.keys.owned): ``metadata.
    abcrl_name`` of its zenoh config, which under TLS is its certificate's name."""
    try:
        meta = json.loads(conf.get_json("metadata"))
    except (zenoh.ZError, ValueError):
        return None
    name = meta.get(NAME_METADATA) if isinstance(meta, dict) else None
    if name is None:
        return None
    try:
        return keys.check_name(name) if isinstance(name, str) else keys.check_name(repr(name))
    except ValueError as exc:
        raise ConfigError(f"zenoh config: metadata.{NAME_METADATA}: {exc}") from None


def _base(config_file: str | None) -> zenoh.Config:
    if config_file:
        path = Path(config_file)
        if not path.is_file():
            raise ConfigError(f"zenoh config file {config_file!r} does not exist")
        try:
            conf = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise ConfigError(f"zenoh config file {config_file!r}: {_zenoh_says(exc)}") from None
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
        _endpoints(conf, "connect/endpoints", connect)
    conf.insert_json5("scouting/multicast/enabled", "false")
    if lease_ms is not None:
        conf.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    return conf


def router_config(listen: list[str], *, config_file: str | None = None) -> zenoh.Config:
    conf = _base(config_file)
    conf.insert_json5("mode", json.dumps("router"))
    if listen:
        _endpoints(conf, "listen/endpoints", listen)
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def _endpoints(conf: zenoh.Config, key: str, endpoints: list[str]) -> None:
    try:
        conf.insert_json5(key, json.dumps(list(endpoints)))
    except zenoh.ZError:
        raise ConfigError(
            f"endpoint {', '.join(map(repr, endpoints))} is not PROTOCOL/ADDRESS:PORT "
            "(e.g. tcp/127.0.0.1:7447)"
        ) from None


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


def payload_size(obj) -> int:
    """The bytes of a sample's or query's payload, without copying them (0: none)."""
    p = obj.payload
    return 0 if p is None else len(p)


def payload_bytes(obj) -> bytes:
    """The payload of a sample or query as bytes (empty when there is none)."""
    p = obj.payload
    return b"" if p is None else p.to_bytes()
