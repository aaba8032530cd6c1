"""What every service process shares: logging, signals, the stop flag."""

from __future__ import annotations

import logging
import signal
import sys
import threading
import time
from collections import Counter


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
