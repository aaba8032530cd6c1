"""What every service process shares: logging, signals, the stop flag."""

from __future__ import annotations

import logging
import queue
import signal
import sys
import threading
import time
from collections import Counter, deque

from abcrl.envs import BUILT_INS, Allow
from abcrl.limits import (
    MAX_INBOX,
    MAX_INBOX_BYTES,
    MAX_INBOX_BYTES_PER_SENDER,
    MAX_INBOX_PER_SENDER,
)
from abcrl.net import keys
from abcrl.net.messages import encode
from abcrl.net.session import client_config, open_session, put, router_config


def setup_logging(role: str, name: str, verbose: bool = False) -> logging.Logger:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format=f"%(asctime)s {role}[{name}] %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    return logging.getLogger(f"abcrl.{role}")


def stop_on_signals() -> threading.Event:
    """SIGINT and SIGTERM set the returned event; loops check it and unwind cleanly."""
    stop = threading.Event()

    def handler(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


class DropLog:
    """Counts refused messages by reason; logs each reason at most once per interval."""

    def __init__(self, log: logging.Logger, interval: float = 10.0) -> None:
        self.log, self.interval = log, interval
        self.counts: Counter[str] = Counter()
        self._last: dict[str, float] = {}

    def __call__(self, reason: str, detail: str) -> None:
        self.counts[reason] += 1
        now = time.monotonic()
        if now - self._last.get(reason, -1e9) >= self.interval:
            self._last[reason] = now
            self.log.warning(
                "dropped a message (%s): %s [%d so far]", reason, detail, self.counts[reason]
            )


class Worker:
    """What a sampler and a planner share: their session, checked name, log, allow-list."""

    def __init__(self, session, name: str, log: logging.Logger, allow=None) -> None:

        self.session, self.name, self.log = session, keys.check_name(name), log
        self.allow = BUILT_INS if allow is None else allow
        self.drop = DropLog(log)


class Inbox:
    """A bounded queue between zenoh callbacks and a service's one working thread.

    A flood must not grow a process without bound, nor crowd out honest
    senders: each sender (a worker name, from the key) may have at most
    ``per_sender`` items and ``per_sender_bytes`` payload bytes waiting, and all
    senders together ``maxsize`` and ``max_bytes``. When any is full a new item is
    refused at once (``refuse(item)``, e.g. an error reply) and counted. A
    ``trusted`` item (a result for tickets its sender holds a lease on) passes the
    global bounds, never its sender's.
    """

    def __init__(
        self,
        drop: DropLog,
        refuse=None,
        maxsize: int | None = None,
        per_sender: int | None = None,
        max_bytes: int = MAX_INBOX_BYTES,
        per_sender_bytes: int = MAX_INBOX_BYTES_PER_SENDER,
    ) -> None:

        self.maxsize = maxsize or MAX_INBOX
        self.per_sender = per_sender or MAX_INBOX_PER_SENDER
        self.max_bytes, self.per_sender_bytes = max_bytes, per_sender_bytes
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._drop, self._refuse = drop, refuse
        self._lock = threading.Lock()
        self._waiting: Counter[str | None] = Counter()
        self._bytes: Counter[str | None] = Counter()
        self._total = self._total_bytes = 0

    def put(
        self,
        item,
        *,
        always: bool = False,
        sender: str | None = None,
        trusted: bool = False,
        size: int = 0,
    ) -> None:
        """``always``: membership events, which are few and must never be lost; ``size``:
        the item's payload bytes."""
        with self._lock:
            if not always:
                if sender is not None and self._waiting[sender] >= self.per_sender:
                    why = f"{self.per_sender} messages of {sender!r} waiting"
                elif sender is not None and self._bytes[sender] + size > self.per_sender_bytes:
                    why = f"{self._bytes[sender]} bytes of {sender!r} waiting"
                elif not trusted and self._total >= self.maxsize:
                    why = f"inbox full ({self.maxsize} waiting)"
                elif not trusted and self._total_bytes + size > self.max_bytes:
                    why = f"inbox full ({self._total_bytes} bytes waiting)"
                else:
                    why = None
                if why is not None:
                    self._drop("overload", why)
                    if self._refuse is not None:
                        self._refuse(item)
                    return
            self._waiting[sender] += 1
            self._bytes[sender] += size
            self._total += 1
            self._total_bytes += size
        self._q.put((sender, size, item))

    def _took(self, entry):
        sender, size, item = entry
        with self._lock:
            self._total -= 1
            self._total_bytes -= size
            self._waiting[sender] -= 1
            self._bytes[sender] -= size
            if self._waiting[sender] <= 0:
                del self._waiting[sender], self._bytes[sender]
        return item

    def get(self, timeout: float | None = None):
        return self._took(self._q.get(timeout=timeout))

    def get_nowait(self):
        return self._took(self._q.get_nowait())


class FairInbox(Inbox):
    """An :class:`Inbox` that hands out its senders' items in turn, not in arrival order:
    a planner's plan requests, each of which may take seconds, so that one client's
    backlog does not make everyone else's requests wait behind it."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._q = _RoundRobin()


class _RoundRobin:
    """A blocking queue of (sender, size, item) entries, served one sender at a time."""

    def __init__(self) -> None:
        self._by_sender: dict[str | None, deque] = {}
        self._turns: deque[str | None] = deque()
        self._ready = threading.Condition()

    def put(self, entry: tuple) -> None:
        with self._ready:
            waiting = self._by_sender.setdefault(entry[0], deque())
            if not waiting:
                self._turns.append(entry[0])
            waiting.append(entry)
            self._ready.notify()

    def get(self, timeout: float | None = None) -> tuple:
        with self._ready:
            if not self._ready.wait_for(lambda: self._turns, timeout):
                raise queue.Empty
            return self._next()

    def get_nowait(self) -> tuple:
        with self._ready:
            if not self._turns:
                raise queue.Empty
            return self._next()

    def _next(self) -> tuple:
        sender = self._turns.popleft()
        waiting = self._by_sender[sender]
        entry = waiting.popleft()
        if waiting:
            self._turns.append(sender)  # its next item after everyone else's
        else:
            del self._by_sender[sender]
        return entry


#: How often a worker says it is not hung, and how long a coordinator waits for
#: that before handing the worker's leases to others. Liveliness cannot see a
#: stopped process (its TCP connection stays up), a missing heartbeat can.
HEARTBEAT_SECONDS = 0.25
SILENT_AFTER_SECONDS = 1.0


class Heartbeat:
    """A daemon thread that puts a heartbeat every HEARTBEAT_SECONDS until stopped.

    On its own thread so that a long block of tickets does not delay it; a
    SIGSTOP stops it with the rest of the process, which is the point.
    """

    def __init__(self, session, role: str, name: str) -> None:

        self._session, self._name = session, name
        self._key = keys.heartbeat(role, name)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, name="heartbeat", daemon=True)

    def __enter__(self) -> Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    def _beat(self) -> None:

        seq = 0
        while not self._stop.is_set():
            put(self._session, self._key, encode("heartbeat", {"worker": self._name, "seq": seq}))
            seq += 1
            self._stop.wait(HEARTBEAT_SECONDS)


def serve(
    role: str,
    make_worker,
    *,
    connect: list[str],
    config: str | None = None,
    name: str | None = None,
    allow: tuple[str, ...] = (),
    verbose: bool = False,
) -> None:
    """A worker's whole life: config → ``with`` session → name check → loop until a signal.

    ``make_worker(session, name, log, allow)`` returns an object with ``run(stop)``.
    Raises ConnectError (no router) or NameRefused (the router's ACL).
    """

    name = keys.check_name(name) if name else keys.default_name(role)
    log = setup_logging(role, name, verbose)
    stop = stop_on_signals()
    conf = client_config(connect, config_file=config)
    with open_session(conf, ", ".join(connect)) as session:
        check_name_is_ours(session, conf, role, name, stop)
        make_worker(session, name, log, Allow(tuple(allow))).run(stop)
    log.info("stopped")


def serve_router(listen: list[str], config: str | None = None) -> None:
    """A zenoh router until SIGINT or SIGTERM (ConnectError: it cannot listen there)."""

    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    log = setup_logging("router", "router", False)
    conf = router_config(listen, config_file=config)
    with open_session(conf, f"listen on {', '.join(listen)}"):
        log.info("router listening on %s", ", ".join(listen))
        while not stop.wait(0.5):
            pass


#: How long a worker starting up waits to hear its own heartbeat back from the router.
NAME_CHECK_SECONDS = 10.0


class NameRefused(RuntimeError):
    """The router does not pass on what this worker says under its name (its ACL)."""


def check_name_is_ours(session, conf, role: str, name: str, stop: threading.Event) -> None:
    """Raise NameRefused unless a heartbeat put under ``name`` comes back through the router.

    A router's ACL drops, silently, everything a worker says under a name its
    certificate does not carry: its token, heartbeats and results. Such a
    worker would take leases whose results never arrive. So before any work it
    puts heartbeats and listens for them on a second session of the same
    identity (the router never sends a put back to the session it came from),
    which only a router that lets this identity speak as ``name`` delivers.
    """

    key = keys.heartbeat(role, name)
    with open_session(conf, "the router (a second session, to check the name)") as probe:
        heard = probe.declare_subscriber(key)
        deadline = time.monotonic() + NAME_CHECK_SECONDS
        while not stop.is_set() and time.monotonic() < deadline:
            put(session, key, encode("heartbeat", {"worker": name, "seq": 0}))
            for _ in range(10):
                if heard.try_recv() is not None:
                    return
                time.sleep(0.02)
        if stop.is_set():
            return
    raise NameRefused(
        f"the router did not pass on this {role}'s heartbeat under the name {name!r} within "
        f"{NAME_CHECK_SECONDS:g} s: is --name the common name of its certificate? (An ACL made "
        "by an older deploy/tls/make_tls.py does not let workers hear their own heartbeat: "
        "make it again.)"
    )
