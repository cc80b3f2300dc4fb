"""Shared pieces of the fused CPU kernels (Numba): compile options and the
serial / parallel dispatch.

Threads: a kernel runs on ``torch.get_num_threads()`` cores, and serially
with one thread, so a forked worker (one torch thread) never starts a
thread pool.
"""

from __future__ import annotations

import numba
import torch

__all__ = ["OPTS", "PARALLEL_MIN_CELLS", "run"]

OPTS = dict(cache=True, nogil=True, boundscheck=False, error_model="numpy",
             # Reassociation lets the reductions vectorise; no flag that
             # assumes finite values (inputs are checked finite upstream).
             fastmath={"reassoc", "contract", "nsz"})


#: Below this many cells the serial kernel is used (thread start-up costs
#: more than it saves).
PARALLEL_MIN_CELLS = 32


def run(serial, parallel, n_cells: int, *args, min_cells: int = PARALLEL_MIN_CELLS) -> None:
    """``parallel(*args)`` on the torch thread count from ``min_cells`` cells
    on (0: from one cell per thread), else ``serial(*args)``."""
    threads = min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)
    if threads > 1 and n_cells >= (min_cells or threads):
        numba.set_num_threads(threads)
        parallel(*args)
    else:
        serial(*args)

