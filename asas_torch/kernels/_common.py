"""Shared pieces of the fused CPU kernels (Numba): compile options and the
serial / parallel dispatch.

Threads: a kernel runs on ``torch.get_num_threads()`` cores, and serially
with one thread, so a forked worker (one torch thread) never starts a
thread pool.
"""

from __future__ import annotations

import numba
import torch

__all__ = ["OPTS", "PARALLEL_MIN_CELLS", "CHUNKS_PER_THREAD", "run", "chunk"]

OPTS = dict(cache=True, nogil=True, boundscheck=False, error_model="numpy",
             # Reassociation lets the reductions vectorise; no flag that
             # assumes finite values (inputs are checked finite upstream).
             fastmath={"reassoc", "contract", "nsz"})


#: Below this many cells the serial kernel is used (thread start-up costs
#: more than it saves).
PARALLEL_MIN_CELLS = 32


#: Chunks of cells per thread of a ``chunked`` parallel kernel (see :func:`run`).
CHUNKS_PER_THREAD = 8


def run(serial, parallel, n_cells: int, *args, min_cells: int = PARALLEL_MIN_CELLS, chunked: bool = False) -> None:
    """``parallel(*args)`` on the torch thread count from ``min_cells`` cells
    on (0: from one cell per thread), else ``serial(*args)``. A ``chunked``
    parallel kernel gets one more argument, the number of chunks of cells
    (:data:`CHUNKS_PER_THREAD` per thread, at most one per cell; see
    :func:`chunk`), so that each chunk allocates its scratch once: the count
    comes from here because ``numba.get_num_threads()`` inside a kernel
    keeps Numba from caching it."""
    threads = min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)
    if threads > 1 and n_cells >= (min_cells or threads):
        numba.set_num_threads(threads)
        if chunked:
            parallel(*args, min(n_cells, threads * CHUNKS_PER_THREAD))
        else:
            parallel(*args)
    else:
        serial(*args)


@numba.njit(**OPTS)
def chunk(c, n, n_chunks):  # pragma: no cover - compiled
    """Cells ``[start, stop)`` of chunk ``c`` of ``n_chunks`` over ``n`` cells."""
    step = (n + n_chunks - 1) // n_chunks
    return c * step, min(n, (c + 1) * step)

