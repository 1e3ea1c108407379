"""Helpers shared by the benchmark scripts (run as ``python benchmarks/<script>.py``)."""

from __future__ import annotations

import os
import platform


def pin_to_one_core() -> str:
    """Pin this process to one core it may run on; say what happened."""
    if not hasattr(os, "sched_setaffinity"):
        return f"not pinned (os.sched_setaffinity unavailable on {platform.system()})"
    allowed = sorted(os.sched_getaffinity(0))
    core = allowed[-1]
    try:
        os.sched_setaffinity(0, {core})
    except OSError as exc:
        return f"not pinned ({exc})"
    return f"pinned to CPU core {core} (of {len(allowed)} allowed)"
