"""Who works for a job: live samplers and planners, their heartbeats, and the wait for one.

Liveliness says who is connected; heartbeats say who is not hung. Both are
watched for the job's whole life (planning needs them too). A token that goes
away counts as a departure only after MEMBERSHIP_DEBOUNCE (a router restart
drops and re-declares every token).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable

import zenoh

from abcrl.net import keys
from abcrl.services.common import SILENT_AFTER_SECONDS, Inbox
from abcrl.services.coordinator.errors import JobTimeout

#: Waiting this long for a worker role is normal (processes starting up).
QUIET_WAIT = 2.0
#: A worker whose liveliness token comes back within this long never left: a
#: router restart drops and re-declares every token, and clients take a few
#: seconds to reconnect. Its leases are handed out again at once regardless.
MEMBERSHIP_DEBOUNCE = 6.0
#: A ticket range [k0, k1).
Range = tuple[int, int]
#: A planner works on one thread with its heartbeat on another; under a heavy
#: plan on a loaded host its beats can lag, so it is called hung later than a sampler.
PLANNER_SILENT_AFTER = 5.0
ROLES = ("sampler", "planner")


class Members:
    """The job's view of the cluster's workers (one thread; zenoh's only notes beats).

    ``release(sampler)`` is called when a sampler goes or goes silent: it hands
    the sampler's leases back and says how many.
    """

    def __init__(self, log: logging.Logger, release: Callable[[str], list[Range]]) -> None:
        self.log, self._release = log, release
        self.samplers: set[str] = set()
        self.planners: set[str] = set()
        #: Workers alive by liveliness but without a heartbeat for their role's limit.
        self.silent: set[str] = set()
        #: worker → when its last heartbeat arrived; written by zenoh's threads for
        #: members only (a heartbeat is only "not hung": the newest one is all that counts).
        self._last_beat: dict[str, float] = {}
        #: (role, name) → when its liveliness token went away (debounced).
        self.leaving: dict[tuple[str, str], float] = {}
        self._decls: list = []

    def of(self, role: str) -> set[str]:
        return self.samplers if role == "sampler" else self.planners

    def beating_since(self, name: str, since: float) -> bool:
        """Is ``name`` a member, not silent nor leaving, with a heartbeat after ``since``?"""
        role = "sampler" if name in self.samplers else "planner"
        return (
            name in self.of(role)
            and name not in self.silent
            and (role, name) not in self.leaving
            and self._last_beat.get(name, -math.inf) > since
        )

    def watch(self, session: zenoh.Session, inbox: Inbox) -> None:
        """Subscribe to both roles' tokens (events go to ``inbox``) and heartbeats."""
        if self._decls:
            return
        for role in ROLES:
            self._decls.append(
                session.liveliness().declare_subscriber(
                    keys.alive_all(role),
                    lambda x, role=role: inbox.put((role, x), always=True),
                    history=True,
                )
            )
            self._decls.append(session.declare_subscriber(keys.heartbeat_all(role), self._beat))

    def close(self) -> None:
        for d in self._decls:
            d.undeclare()
        self._decls = []

    def _beat(self, sample) -> None:
        """On zenoh's thread: note the time for a member; everything else is ignored at once."""
        name = keys.name_of(sample.key_expr)
        if name in self.samplers or name in self.planners:  # only members: names cost memory
            self._last_beat[name] = time.monotonic()

    def token(self, role: str, sample) -> None:
        """A liveliness event of ``role``: joined, back, or going. A token whose name is
        not a key chunk is no member: its keys (a plan request's) could not be made."""
        name = keys.name_of(sample.key_expr)
        try:
            keys.check_name(name)
        except ValueError:
            return
        members = self.of(role)
        now = time.monotonic()
        if sample.kind == zenoh.SampleKind.PUT:
            gone_at = self.leaving.pop((role, name), None)
            if gone_at is not None:
                self.log.warning("%s %s is back after %.1f s", role, name, now - gone_at)
            elif name not in members:
                self.log.info("%s %s joined", role, name)
            members.add(name)
            return
        if name not in members or (role, name) in self.leaving:
            return
        self.leaving[(role, name)] = now
        if role == "sampler":
            ranges = self._release(name)
            self.log.warning("sampler %s gone; %s", name, _pooled(ranges))
        else:
            self.log.warning("planner %s gone", name)

    def check(self, now: float) -> None:
        """The periodic checks: heartbeats, then departures."""
        self._check_heartbeats(now)
        self._settle(now)

    def _check_heartbeats(self, now: float) -> None:
        """Hand a hung sampler's leases to the others (its late results become duplicates);
        a hung planner is not asked (and what it was asked is given up)."""
        for role, limit in (("sampler", SILENT_AFTER_SECONDS), ("planner", PLANNER_SILENT_AFTER)):
            for name in self.of(role):
                quiet = now - self._last_beat.setdefault(name, now)
                if name in self.silent:
                    if quiet <= limit:
                        self.silent.discard(name)
                        self.log.warning("%s %s is beating again", role, name)
                    continue
                if quiet > limit:
                    self.silent.add(name)
                    if role == "sampler":
                        pooled = _pooled(self._release(name))
                        self.log.warning(
                            "sampler %s silent for %.1f s (hung?); %s", name, quiet, pooled
                        )
                    else:
                        self.log.warning("planner %s silent for %.1f s (hung?)", name, quiet)

    def _settle(self, now: float) -> None:
        """Workers gone for longer than MEMBERSHIP_DEBOUNCE have left."""
        for (role, name), gone_at in list(self.leaving.items()):
            if now - gone_at > MEMBERSHIP_DEBOUNCE:
                del self.leaving[(role, name)]
                self.of(role).discard(name)
                self.silent.discard(name)
                self._last_beat.pop(name, None)
                self.log.warning("%s %s left", role, name)


class WorkerWait:
    """The wait for a worker of one role: a warning after QUIET_WAIT, JobTimeout after
    ``timeout``. :meth:`found` restarts the clock; :meth:`none` is called while there is none.
    ``what`` says the state in the warning, e.g. "no sampler alive".
    """

    def __init__(self, what: str, timeout: float, log: logging.Logger) -> None:
        self.what, self.timeout, self.log = what, timeout, log
        self.since: float | None = None
        self._warned = False

    def found(self) -> None:
        self.since, self._warned = None, False

    def none(self, now: float, give_up: Callable[[], str]) -> None:
        """Raise JobTimeout(give_up()) once there has been none for ``timeout``."""
        if self.since is None:
            self.since = now
        if not self._warned and now - self.since > QUIET_WAIT:
            self._warned = True  # workers just starting up are not worth a warning
            self.log.warning("%s; waiting up to %g s", self.what, self.timeout)
        if now - self.since > self.timeout:
            raise JobTimeout(give_up())


def _pooled(ranges: list[Range]) -> str:
    """``2 lease(s) back to the pool: tickets [0, 40) [40, 80)`` (what another sampler redoes)."""
    text = f"{len(ranges)} lease(s) back to the pool"
    if ranges:
        text += ": tickets " + " ".join(f"[{k0}, {k1})" for k0, k1 in ranges)
    return text
