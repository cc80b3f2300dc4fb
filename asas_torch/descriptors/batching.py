"""Sub-batches of cells sized by a memory budget (GIST, Textons).

A descriptor's filtering makes temporaries whose size grows with the number
of cells filtered at once (FFT spectra, row/column products). Filtering a
few megabytes at a time keeps the working set near the caches and the peak
memory bounded by the budget, not by the chunk handed in.

Example:
    >>> [s for s in memory_batches(10, 4 * 2**20, 12 * 2**20)]
    [slice(0, 3, None), slice(3, 6, None), slice(6, 9, None), slice(9, 10, None)]
"""

from __future__ import annotations

from collections.abc import Iterator

__all__ = ["DEFAULT_BUDGET", "batch_size", "memory_batches"]

#: Bytes of temporaries per sub-batch unless a caller measured better.
DEFAULT_BUDGET = 12 * 2**20


def batch_size(bytes_per_item: int, budget: int = DEFAULT_BUDGET) -> int:
    """Items per sub-batch: as many as fit in ``budget`` bytes, at least one."""
    if bytes_per_item <= 0:
        raise ValueError(f"bytes_per_item: expected a positive byte count, got {bytes_per_item!r}")
    if budget <= 0:
        raise ValueError(f"budget: expected a positive byte count, got {budget!r}")
    return max(1, int(budget // bytes_per_item))


def memory_batches(n: int, bytes_per_item: int, budget: int = DEFAULT_BUDGET) -> Iterator[slice]:
    """Consecutive slices covering ``range(n)``, each within ``budget`` bytes.

    Args:
        n: number of items (cells).
        bytes_per_item: temporaries one item costs.
        budget: bytes per sub-batch (one item even if it alone is larger).

    Yields:
        ``slice(start, stop)`` in order; nothing for ``n == 0``.
    """
    step = batch_size(bytes_per_item, budget)
    for start in range(0, n, step):
        yield slice(start, min(start + step, n))
