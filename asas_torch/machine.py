"""What this machine offers the parallel parts (the archive runner, the index),
and what it is (for the measurements that depend on it)."""

from __future__ import annotations

import os
import platform
from pathlib import Path

__all__ = ["usable_cores", "default_workers", "cpu_name"]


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


def cpu_name() -> str:
    """The CPU (Linux ``/proc/cpuinfo``: model name, family and model, the
    widest vector extension; else ``platform``). Pages of measurements name
    it: rates follow the GEMM and vector width, and CNN trainings are
    reproducible bit for bit on one kind of CPU only."""
    try:
        info = {}
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            info.setdefault(key.strip(), value.strip())
        flags = info.get("flags", "").split()
        vec = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "no AVX2"
        return f"{info['model name']} (family {info.get('cpu family', '?')}, model {info.get('model', '?')}), {vec}"
    except (OSError, KeyError):
        return platform.processor() or platform.machine()
