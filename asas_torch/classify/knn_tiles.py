"""The CPU path of the k-NN search: the library cut into tiles in the layout
of the distance product (:class:`PreparedLibrary`), and the search over them
(:func:`tiled_search`): blocks of queries times one tile at a time, each
distance tile merged by the compiled kernel
(:func:`~asas_torch.kernels.smallest_k_update`) into every query's running
``k`` smallest while it is still in cache.
"""

from __future__ import annotations

import contextlib
import math
import threading
from concurrent.futures import ThreadPoolExecutor

import torch

__all__ = ["PreparedLibrary", "tiled_search"]

#: Query rows per block and library rows per tile (at most) on the fused CPU
#: path: 64 x 5,120 (1.3 MB of distances, inside a core's 2 MB L2) measured
#: fastest in CPU time per query, one thread, at 10,000 and 100,000 library
#: rows, against 32, 96 and 128 rows and tiles of 2,560 and 10,240.
_BLOCK_ROWS = 64
_TILE_ROWS = 5_120
#: Blocks of this many query rows once every thread gets at least
#: ``_LARGE_BLOCKS_PER_THREAD`` of them: each library tile is then read once
#: per 256 queries, not 64 (on a Zen 5 EPYC with 1 MB of L2 per core, 2
#: threads: +8-11 % at 10,000 and 100,000 library rows, against 64 and 128;
#: 512 gained nothing more). Smaller searches keep 64-row blocks, so that
#: a few hundred queries still spread over the threads.
_LARGE_BLOCK_ROWS = 256
_LARGE_BLOCKS_PER_THREAD = 4
#: Strided groups per tile (against 128).
_TILE_GROUPS = 256


class PreparedLibrary:
    """A library in the layout of the distance product, built once per
    library (a classifier keeps one from ``fit``), reused by every search.

    Args:
        library: ``(N, D)`` float32 or float64 tensor, on any device.
        sq_norms: optional precomputed ``(N,)`` squared row norms.

    Attributes:
        library: the rows (for the exact recomputation of the winners).
        tiles: ``(n_tiles, D + 1, T)``: per tile, ``-2 l^T`` over the squared
            norms; padding columns (up to ``n_tiles * T``) have norm +inf.
        n_groups: strided groups per tile (``T`` is a multiple of it).
    """

    def __init__(self, library: torch.Tensor, sq_norms: torch.Tensor | None = None):
        n, dim = library.shape
        self.library = library
        sq = (library * library).sum(1) if sq_norms is None else sq_norms.to(library)
        n_tiles = max(1, math.ceil(n / _TILE_ROWS))
        per_tile = math.ceil(n / n_tiles)
        self.n_groups = _TILE_GROUPS if per_tile >= 16 * _TILE_GROUPS else max(1, min(64, per_tile))
        width = math.ceil(per_tile / self.n_groups) * self.n_groups
        flat = torch.zeros(dim + 1, n_tiles * width, dtype=library.dtype, device=library.device)
        flat[:dim, :n] = library.T * -2.0
        flat[dim, :] = float("inf")
        flat[dim, :n] = sq
        self.tiles = flat.view(dim + 1, n_tiles, width).permute(1, 0, 2).contiguous()
        self.width = width

    @property
    def flat(self) -> torch.Tensor:
        """``(D + 1, n_tiles * T)``: the tiles side by side (the torch path)."""
        t = self.tiles
        return t.permute(1, 0, 2).reshape(t.shape[1], -1)


def tiled_search(queries: torch.Tensor, library: PreparedLibrary, vals: torch.Tensor, idx: torch.Tensor) -> None:
    """The CPU path: blocks of 64 queries (256 in large searches), each
    against the tiles in turn (one product, then the compiled merge into the
    running k smallest).

    With several torch threads, each thread takes whole blocks (the product
    on one thread, the kernel serial) from a shared queue: the only
    synchronisation is the end of the search. (Two thread pools, torch's for
    the product and Numba's for the kernel, taking turns on every tile
    cost up to 20x when another process held a core.)

    Args:
        queries: ``(M, D)`` CPU tensor of the library's dtype.
        library: the prepared library.
        vals, idx: ``(M, k)`` outputs (dtype of the library, int64): each
            query's ``k`` smallest expanded distances ``|l|^2 - 2 q.l``,
            sorted, and their library rows (ties: the lower row first).
    """
    from asas_torch.kernels import smallest_k_update  # Numba loads only when used

    m_rows, dim = queries.shape
    large = m_rows >= _LARGE_BLOCK_ROWS * _LARGE_BLOCKS_PER_THREAD * max(1, torch.get_num_threads())
    block = min(m_rows, _LARGE_BLOCK_ROWS if large else _BLOCK_ROWS)
    starts = iter(range(0, m_rows, block))
    lock = threading.Lock()
    vals.fill_(float("inf"))

    def work() -> None:
        q_aug = torch.ones(block, dim + 1, dtype=queries.dtype)
        tile = torch.empty(block, library.width, dtype=queries.dtype)
        while True:
            with lock:
                s0 = next(starts, None)
            if s0 is None:
                return
            s1 = min(m_rows, s0 + block)
            qa, t_buf = q_aug[: s1 - s0], tile[: s1 - s0]
            qa[:, :dim] = queries[s0:s1]
            for t in range(library.tiles.shape[0]):
                torch.mm(qa, library.tiles[t], out=t_buf)
                smallest_k_update(t_buf, t * library.width, library.n_groups, vals[s0:s1], idx[s0:s1])

    n_blocks = math.ceil(m_rows / block)
    if n_blocks == 1 or (_POOL_STATE["active"] == 0 and torch.get_num_threads() == 1):
        work()
        return
    with _torch_threads_lent() as threads:
        with ThreadPoolExecutor(min(threads, n_blocks)) as pool:
            for f in [pool.submit(work) for _ in range(min(threads, n_blocks))]:
                f.result()


#: Searches running on their own threads, and torch's thread count before the first.
_POOL_STATE = {"active": 0, "threads": 1}
_POOL_LOCK = threading.Lock()


@contextlib.contextmanager
def _torch_threads_lent():
    """Torch on one thread while searches run their own (so the product of
    one block does not start a pool of its own); yields the count to use.
    Concurrent searches share it: the count is restored when the last ends."""
    with _POOL_LOCK:
        if _POOL_STATE["active"] == 0:
            _POOL_STATE["threads"] = torch.get_num_threads()
            torch.set_num_threads(1)
        _POOL_STATE["active"] += 1
        threads = _POOL_STATE["threads"]
    try:
        yield threads
    finally:
        with _POOL_LOCK:
            _POOL_STATE["active"] -= 1
            if _POOL_STATE["active"] == 0:
                torch.set_num_threads(_POOL_STATE["threads"])
