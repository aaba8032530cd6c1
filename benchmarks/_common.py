"""Shared bits for the benchmark scripts: how they describe the run."""

from __future__ import annotations

import os
import platform
import shlex
import sys


def header(title: str) -> None:
    print(f"# {title}")
    print(f"command: {shlex.join([sys.executable, *sys.argv])}")
    cpu = "unknown cpu"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    print(f"machine: {cpu}, {os.cpu_count()} cores, Python {platform.python_version()}")


def pin_to_one_core() -> None:
    """One core, one BLAS thread: 'per core' figures mean that."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})


def seed_range(text: str) -> list[int]:
    """``--seeds``: "3-7" (both ends in), "4" or "1,5,9"."""
    a, _, b = text.partition("-")
    return list(range(int(a), int(b) + 1)) if b else [int(t) for t in text.split(",")]
