"""What this machine offers the parallel parts (the archive runner, the index)."""

from __future__ import annotations

import os

__all__ = ["usable_cores", "default_workers"]


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS says)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def default_workers() -> int:
    """Worker processes unless told: one per core, up to 4, and none on a
    single core. Measured on two cores (2,000-image synthetic archive,
    ``scripts/bench_classify.py``): two workers classify about 1.6x as many
    images per second as the in-process path."""
    cores = usable_cores()
    return 0 if cores < 2 else min(cores, 4)
