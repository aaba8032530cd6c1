"""The key-expression layout. Every job key carries the job id.

abcrl/v1/alive/{role}/{name}            liveliness tokens (role: job, sampler, planner)
abcrl/v1/heartbeat/{role}/{name}        put (worker), every HEARTBEAT_SECONDS: "not hung"
abcrl/v1/jobs/{job}/spec                queryable (coordinator): the job spec
abcrl/v1/jobs/{job}/lease               queryable (coordinator): a block of tickets
abcrl/v1/jobs/{job}/results/{worker}    put (sampler): one message per block
abcrl/v1/jobs/{job}/refused/{worker}    put (sampler): it will not run this job, and why
abcrl/v1/jobs/{job}/done                put (coordinator): drop this job
abcrl/v1/jobs/{job}/policy              put (coordinator): the returned policy
abcrl/v1/planner/{name}/plan/{job}      queryable (planner): plan in θ̂
abcrl/v1/planner/{name}/cancel/{job}    put (coordinator): stop planning for this job

A job id may start with its coordinator's name and OWNER (``c-1~job-1a2b3c4d5e6f``):
under TLS the router's ACL lets a coordinator's certificate serve, end and plan only
the jobs under its own name (deploy/tls/make_tls.py), so no other client can answer a
job's spec or leases, or say it is done.
"""

from __future__ import annotations

import os
import re
import socket
import uuid

PREFIX = "abcrl/v1"
ROLES = ("job", "sampler", "planner", "coordinator")
_SAFE = re.compile(r"[A-Za-z0-9_.-]{1,128}")


#: Between a coordinator's name and the rest of a job id: no name or job id holds it.
OWNER = "~"
#: A job id: optionally under its coordinator's name, ``NAME~job-…``.
JOB_ID = r"(?:[A-Za-z0-9_.-]{1,128}~)?[A-Za-z0-9_-]{1,64}"


def owned(job: str, owner: str | None) -> str:
    """The id ``job`` under ``owner``'s name (unchanged when there is no owner)."""
    return job if owner is None else f"{check_name(owner)}{OWNER}{job}"


def check_name(name: str) -> str:
    """Names become key chunks: no '/', wildcards or other special characters."""
    if not _SAFE.fullmatch(name):
        raise ValueError(
            f"name {name!r} must be 1–128 characters from A–Z a–z 0–9 _ . - (it is a key chunk)"
        )
    return name


def default_name(role: str) -> str:
    host = re.sub(r"[^A-Za-z0-9_.-]", "-", socket.gethostname())[:40] or "host"
    return f"{role}-{host}-{os.getpid()}-{uuid.uuid4().hex[:6]}"


def check_job(job: str) -> str:
    """A job id is a key chunk too (abcrl.net.messages checks the ones that arrive)."""
    if not re.fullmatch(JOB_ID, job):
        raise ValueError(f"job id {job!r} is not [NAME~]ID, ID of A–Z a–z 0–9 _ -")
    return job


def alive(role: str, name: str) -> str:
    return f"{PREFIX}/alive/{role}/{check_job(name) if role == 'job' else check_name(name)}"


def alive_all(role: str) -> str:
    return f"{PREFIX}/alive/{role}/*"


def heartbeat(role: str, name: str) -> str:
    return f"{PREFIX}/heartbeat/{role}/{check_name(name)}"


def heartbeat_all(role: str) -> str:
    return f"{PREFIX}/heartbeat/{role}/*"


def name_of(key: str) -> str:
    """The last chunk of a key (a job id or a worker name)."""
    return str(key).rsplit("/", 1)[-1]


def spec(job: str) -> str:
    return f"{PREFIX}/jobs/{job}/spec"


def lease(job: str) -> str:
    return f"{PREFIX}/jobs/{job}/lease"


def results(job: str, worker: str) -> str:
    return f"{PREFIX}/jobs/{job}/results/{check_name(worker)}"


def results_all(job: str) -> str:
    return f"{PREFIX}/jobs/{job}/results/*"


def refused(job: str, worker: str) -> str:
    return f"{PREFIX}/jobs/{job}/refused/{check_name(worker)}"


def refused_all(job: str) -> str:
    return f"{PREFIX}/jobs/{job}/refused/*"


def done(job: str) -> str:
    return f"{PREFIX}/jobs/{job}/done"


DONE_ALL = f"{PREFIX}/jobs/*/done"


def policy(job: str) -> str:
    return f"{PREFIX}/jobs/{job}/policy"


def plan(planner: str, job: str) -> str:
    return f"{PREFIX}/planner/{check_name(planner)}/plan/{job}"


def plan_all(planner: str) -> str:
    return f"{PREFIX}/planner/{check_name(planner)}/plan/*"


def cancel(planner: str, job: str) -> str:
    return f"{PREFIX}/planner/{check_name(planner)}/cancel/{job}"


def cancel_all(planner: str) -> str:
    return f"{PREFIX}/planner/{check_name(planner)}/cancel/*"


def job_of(key: str) -> str | None:
    """The job id of a ``abcrl/v1/jobs/{job}/...`` key."""
    parts = str(key).split("/")
    return parts[3] if len(parts) > 3 and parts[2] == "jobs" else None
