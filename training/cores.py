"""How many CPU cores this process may use, in a module without torch, so that dataset
generation (which does not load torch) and the training loop count the same cores."""

from __future__ import annotations

import os


def usable_cores() -> int:
    """The CPU cores this process may run on: its affinity mask where the OS has one (``taskset``,
    a batch scheduler's CPU set), else every core the machine has."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1
