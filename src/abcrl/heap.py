"""Freed memory stays in the process, because fresh pages are slow to touch on some hosts.

glibc gives every block over 32 MiB its own mapping and unmaps it when freed, and it
hands the top of the heap back to the system. A plan's features (about 400 MB for a
mountain-car plan of 2000 rollouts, when LSPI still kept them all; abcrl.lspi now holds
about 80 MB) were therefore faulted in afresh by every plan.
On a 2-core virtual machine, where a page fault costs far more than on bare metal,
a warm planner took 3.4 s a plan after a few seconds idle, and 0.5 s with the memory
kept (``python benchmarks/heap.py``). abcrl's processes are long-lived and allocate
the same sizes over and over, so they keep what they free: blocks up to 1 GiB come
from the heap, and the heap is never trimmed. The cost is that a process holds on
to its largest footprint until it exits.
"""

from __future__ import annotations

import ctypes
import ctypes.util

_M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
_M_MMAP_THRESHOLD = -3
_LARGEST_FROM_HEAP = 1 << 30  # larger blocks still get their own mapping


def keep_freed_memory() -> bool:
    """Keep freed memory for reuse (glibc); whether it took effect (False elsewhere)."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):  # not glibc: its allocator decides
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    trim = mallopt(_M_TRIM_THRESHOLD, 2**31 - 1)
    mmap = mallopt(_M_MMAP_THRESHOLD, _LARGEST_FROM_HEAP)
    return bool(trim and mmap)
