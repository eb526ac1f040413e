"""How many workers a command runs by default: one per core this process may use, at most 8.

Every command's --workers means the same: how many of its jobs run at once
(threads for tile, render, import and localize's matching).
"""

from __future__ import annotations

import os

MAX_DEFAULT_WORKERS = 8  # past this, the disk or memory bandwidth, not the cores, sets the pace


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity, as a container or taskset limits it)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def default_workers() -> int:
    """--workers when it is not given: one per usable core, at most 8."""
    return max(1, min(MAX_DEFAULT_WORKERS, usable_cores()))
