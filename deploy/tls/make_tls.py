#!/usr/bin/env python3
"""Make a CA, certificates and zenoh configs for an abcrl cluster over TLS + mTLS with ACLs.

    python deploy/tls/make_tls.py OUT --router-host router.example.org --router-host 10.0.0.5 \\
        --connect tls/router.example.org:7447 \\
        --sampler s-1 --sampler s-2 --planner p-1 --coordinator c-1 [--observer o-1]

OUT receives:

- ``ca.pem`` (give it to every host) and ``ca-key.pem`` (keep it offline);
- ``router/cert.pem``, ``router/key.pem`` and ``router.json5``: TLS listener,
  client certificates required (mTLS), and an access-control list that denies
  by default and gives each role only the keys it needs;
- per worker ``NAME/cert.pem``, ``NAME/key.pem`` and ``NAME.json5`` (a client
  config). A worker's certificate common name is its name, and the ACL ties
  a sampler's results, refusals and heartbeat keys to it: sampler ``s-1`` can
  publish results (and say why it refuses a job) only as ``s-1``, never a job's
  ``done`` or policy.

Start each role with its config, e.g. ``abcrl sampler --config OUT/s-1.json5
--connect tls/router.example.org:7447 --name s-1``. Needs ``openssl``.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

P = "abcrl/v1"
ROLES = ("sampler", "planner", "coordinator", "observer")


def openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True, text=True)


def make_ca(out: Path, days: int) -> None:
    openssl(
        "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
        "-nodes", "-keyout", str(out / "ca-key.pem"), "-out", str(out / "ca.pem"),
        "-days", str(days), "-subj", "/CN=abcrl-ca",
        "-addext", "basicConstraints=critical,CA:TRUE",
        "-addext", "keyUsage=critical,keyCertSign,cRLSign",
    )  # fmt: skip


def make_cert(out: Path, name: str, hosts: list[str], server: bool, days: int) -> None:
    """A leaf certificate with CN = name, signed by the CA in ``out``."""
    d = out / name
    d.mkdir(parents=True, exist_ok=True)
    san = [f"IP:{h}" if _is_ip(h) else f"DNS:{h}" for h in hosts or [name]]
    usage = "serverAuth,clientAuth" if server else "clientAuth"
    with tempfile.TemporaryDirectory() as tmp:
        csr, ext = Path(tmp) / "req.csr", Path(tmp) / "ext.cnf"
        ext.write_text(
            f"subjectAltName={','.join(san)}\nextendedKeyUsage={usage}\n"
            "basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\n"
        )
        openssl(
            "req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
            "-keyout", str(d / "key.pem"), "-out", str(csr), "-subj", f"/CN={name}",
        )  # fmt: skip
        openssl(
            "x509", "-req", "-in", str(csr), "-CA", str(out / "ca.pem"),
            "-CAkey", str(out / "ca-key.pem"), "-CAcreateserial", "-out", str(d / "cert.pem"),
            "-days", str(days), "-extfile", str(ext),
        )  # fmt: skip
    (d / "key.pem").chmod(0o600)


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
        return True
    except ValueError:
        return False


def rule(rid: str, flow: str, messages: list[str], key_exprs: list[str]) -> dict:
    return {
        "id": rid,
        "permission": "allow",
        "flows": [flow],
        "messages": messages,
        "key_exprs": key_exprs,
    }


def own_heartbeat(role: str, name: str) -> list[dict]:
    """A worker hears its own heartbeat: at start it checks that the router passes on
    what it says under ``name`` (a name not in its certificate is told so and exits)."""
    beat = [f"{P}/heartbeat/{role}/{name}"]
    return [
        rule(f"{name}-beat-sub", "ingress", ["declare_subscriber"], beat),
        rule(f"{name}-beat-hear", "egress", ["put"], beat),
    ]


def role_rules(role: str, name: str) -> list[dict]:
    """What ``name`` may send into the router (ingress) and receive from it (egress)."""
    if role in ("sampler", "planner"):
        return [*_role_rules(role, name), *own_heartbeat(role, name)]
    return _role_rules(role, name)


def _role_rules(role: str, name: str) -> list[dict]:
    jobs = f"{P}/jobs/*"
    if role == "sampler":
        mine = [f"{jobs}/results/{name}", f"{jobs}/refused/{name}", f"{P}/heartbeat/sampler/{name}"]
        return [
            rule(f"{name}-put", "ingress", ["put"], mine),
            rule(f"{name}-ask", "ingress", ["query"], [f"{jobs}/spec", f"{jobs}/lease"]),
            rule(f"{name}-sub", "ingress", ["declare_subscriber"], [f"{jobs}/done"]),
            rule(f"{name}-token", "ingress", ["liveliness_token"], [f"{P}/alive/sampler/{name}"]),
            rule(
                f"{name}-watch",
                "ingress",
                ["declare_liveliness_subscriber", "liveliness_query"],
                [f"{P}/alive/job/*"],
            ),
            rule(f"{name}-done", "egress", ["put"], [f"{jobs}/done"]),
            rule(f"{name}-answers", "egress", ["reply"], [f"{jobs}/spec", f"{jobs}/lease"]),
            rule(f"{name}-jobs", "egress", ["liveliness_token"], [f"{P}/alive/job/*"]),
        ]
    if role == "planner":
        plan = [f"{P}/planner/{name}/plan/*"]
        cancel = [f"{P}/planner/{name}/cancel/*"]
        return [
            rule(f"{name}-serve", "ingress", ["declare_queryable", "reply"], plan),
            rule(f"{name}-token", "ingress", ["liveliness_token"], [f"{P}/alive/planner/{name}"]),
            rule(f"{name}-put", "ingress", ["put"], [f"{P}/heartbeat/planner/{name}"]),
            rule(f"{name}-sub", "ingress", ["declare_subscriber"], cancel),
            rule(f"{name}-asked", "egress", ["query"], plan),
            rule(f"{name}-cancelled", "egress", ["put"], cancel),
        ]
    if role == "coordinator":
        # Only the jobs under its own name (abcrl.net.keys.owned: NAME~job-…): no other
        # coordinator's certificate can answer their specs and leases, end them, or plan.
        mine = f"{name}~$*"
        own = f"{P}/jobs/{mine}"
        served = [f"{own}/spec", f"{own}/lease"]
        heard = [f"{own}/results/*", f"{own}/refused/*", f"{P}/heartbeat/sampler/*",
                 f"{P}/heartbeat/planner/*"]  # fmt: skip
        members = [f"{P}/alive/sampler/*", f"{P}/alive/planner/*"]
        said = [f"{own}/done", f"{own}/policy", f"{P}/planner/*/cancel/{mine}"]
        plans = [f"{P}/planner/*/plan/{mine}"]
        return [
            rule(f"{name}-serve", "ingress", ["declare_queryable", "reply"], served),
            rule(f"{name}-listen", "ingress", ["declare_subscriber"], heard),
            rule(f"{name}-token", "ingress", ["liveliness_token"], [f"{P}/alive/job/{mine}"]),
            rule(
                f"{name}-watch",
                "ingress",
                ["declare_liveliness_subscriber", "liveliness_query"],
                members,
            ),
            rule(f"{name}-say", "ingress", ["put"], said),
            rule(f"{name}-ask", "ingress", ["query"], plans),
            rule(f"{name}-asked", "egress", ["query"], served),
            rule(f"{name}-hear", "egress", ["put"], heard),
            rule(f"{name}-members", "egress", ["liveliness_token"], members),
            rule(f"{name}-answers", "egress", ["reply"], plans),
        ]
    if role == "observer":  # reads the returned policies and job ends, nothing else
        said = [f"{jobs}/done", f"{jobs}/policy"]
        return [
            rule(f"{name}-sub", "ingress", ["declare_subscriber"], said),
            rule(f"{name}-get", "egress", ["put"], said),
        ]
    raise ValueError(role)


#: Every client may learn which subscribers and queryables exist under abcrl/:
#: publishers and queriers only send where someone listens (writer-side
#: filtering), and a declaration carries no data.
DECLARATIONS = rule(
    "see-declarations", "egress", ["declare_subscriber", "declare_queryable"], [f"{P}/**"]
)


def acl(workers: list[tuple[str, str]]) -> dict:
    rules, subjects, policies = [DECLARATIONS], [], []
    for role, name in workers:
        mine = [DECLARATIONS, *role_rules(role, name)]
        rules += mine[1:]
        subjects.append({"id": f"cn-{name}", "cert_common_names": [name]})
        policies.append(
            {"id": f"{role}-{name}", "rules": [r["id"] for r in mine], "subjects": [f"cn-{name}"]}
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def tls_block(out: Path, name: str, listen: bool) -> dict:
    side = "listen" if listen else "connect"
    return {
        "root_ca_certificate": str((out / "ca.pem").resolve()),
        f"{side}_private_key": str((out / name / "key.pem").resolve()),
        f"{side}_certificate": str((out / name / "cert.pem").resolve()),
        "enable_mtls": True,
        "verify_name_on_connect": True,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--router-host", action="append", required=True, help="name or IP (repeat)")
    ap.add_argument("--listen", default="tls/0.0.0.0:7447", help="router listen endpoint")
    ap.add_argument("--connect", action="append", default=[], help="endpoint for client configs")
    for role in ROLES:
        ap.add_argument(f"--{role}", action="append", default=[], metavar="NAME")
    ap.add_argument("--days", type=int, default=825)
    args = ap.parse_args(argv)

    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    workers = [(role, n) for role in ROLES for n in getattr(args, role)]
    names = [n for _, n in workers]
    if len(set(names)) != len(names) or "router" in names:
        ap.error("worker names must be unique and not 'router'")
    for name in names:  # a key chunk, as abcrl.net.keys.check_name has it
        if not re.fullmatch(r"[A-Za-z0-9_.-]{1,128}", name):
            ap.error(f"name {name!r} must be 1-128 characters from A-Z a-z 0-9 _ . -")
    make_ca(out, args.days)
    make_cert(out, "router", args.router_host, server=True, days=args.days)
    for _, name in workers:
        make_cert(out, name, [], server=False, days=args.days)

    router = {
        "mode": "router",
        "listen": {"endpoints": [args.listen]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": tls_block(out, "router", listen=True)}},
        "access_control": acl(workers),
    }
    (out / "router.json5").write_text(json.dumps(router, indent=2) + "\n")
    for _, name in workers:
        client = {
            # the name its jobs go under (abcrl.net.session.config_owner), as the ACL expects
            "metadata": {"abcrl_name": name},
            "mode": "client",
            "connect": {"endpoints": args.connect},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"tls": tls_block(out, name, listen=False)}},
        }
        (out / f"{name}.json5").write_text(json.dumps(client, indent=2) + "\n")
    print(f"wrote CA, router and {len(workers)} client certificates and configs to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
