"""BLAS on one thread, so that a plan's weights do not depend on threads.

OpenBLAS's threaded products round differently from its one-thread products
(plans came out 6e-11 apart with 1 and 2 threads), and abcrl's parallelism is
one process per core anyway. BLAS builds hold their thread count in one of two
ways, and each needs its own rule:

- **One pool for the process** (OpenBLAS's pthreads build: numpy's wheels).
  The count is pinned to one thread once, by :func:`pin_process` at
  ``import abcrl``, and never given back. A limit taken and given back around
  each plan is not safe there: the threads of one process share the count, and
  threadpoolctl (≥ 3.8) lets only one thread change it while the others'
  changes silently do nothing. Two services planning on threads of one process
  then had part of a plan run on two threads.
- **A pool per thread** (OpenMP builds): :func:`one_thread` limits the calling
  thread around each plan.

If something raises the count after the import, :func:`one_thread` says so
once: the plans may then differ from another process's in their last bits.
"""

from __future__ import annotations

import threading
import warnings
from collections.abc import Iterator
from contextlib import contextmanager

from threadpoolctl import threadpool_info, threadpool_limits

_warned = threading.Event()


def pin_process() -> None:
    """BLAS on one thread for the rest of this process."""
    threadpool_limits(1, user_api="blas")


@contextmanager
def one_thread() -> Iterator[None]:
    """BLAS on one thread on this thread, inside; a warning if it cannot be had."""
    with threadpool_limits(1, user_api="blas"):
        if not _warned.is_set():
            _warn_if_threaded()
        yield


def _warn_if_threaded() -> None:
    counts = [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]
    threads = max((n for n in counts if n is not None), default=1)
    if threads > 1 and not _warned.is_set():
        _warned.set()
        warnings.warn(
            f"BLAS runs on {threads} threads here although abcrl asked for one "
            "(something in this process changed the count after abcrl was imported): "
            "plans may differ from another process's in their last bits",
            RuntimeWarning,
            stacklevel=4,
        )
