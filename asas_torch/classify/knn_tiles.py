"""The CPU path of the k-NN search: the library cut into tiles in the layout
of the distance product (:class:`PreparedLibrary`), and the search over them
(:func:`tiled_search`): blocks of queries times one tile at a time, each
distance tile merged by the compiled kernel
(:func:`~asas_torch.kernels.smallest_k_update`) into every query's running
``k`` smallest while it is still in cache.

Large float32 searches (at least 20,000 library rows, and a large search's
count of queries: 2,048 on 2 threads) on CPUs with int8 dot products
(AVX-512 VNNI or AVX VNNI) take an int8 distance product instead, about a
quarter of the float32 product's cost, and stay exact by a certificate
(:class:`QuantisedLibrary`):

1. queries and library are centred on the library mean (distances do not
   change) and each row is stored as int8 times its own scale, ``x = s a +
   e`` (``s = max|x| / 127``);
2. each tile's int8 product gives, per query and row, a lower bound of the
   squared distance (Cauchy-Schwarz on the rounding residuals ``e``;
   :func:`~asas_torch.kernels.lower_bound_update`), and each query keeps its
   ``K'`` smallest bounds (``K' = max(2k, k + 16)``, the same merge);
3. the ``K'`` candidates' distances are computed directly
   (:func:`~asas_torch.kernels.nearest_candidates`) and the ``k`` nearest
   kept;
4. the certificate: when the ``K'``-th smallest bound, less a float32
   slack, exceeds the ``k``-th candidate distance, no row left out can be
   nearer, and the result is the float32 search's. A query that fails it
   (1 in 20,000 standard-normal queries at 100,000 rows) is searched again
   by the float32 path.

The result is every query's exact ``k`` nearest, up to float32 ties (rows
whose distances differ by less than float32 resolves), ordered by the
direct distance, then row. The float32 path selects by the expanded form
``|l|^2 - 2 q.l``, which loses digits where the rows lie far from the origin
against their spacing; on well-conditioned data the two give the same
neighbours up to those ties, but on such data the float32 path can be
wrong where the int8 path (centred) is not, so a query's neighbours can
then depend on whether its search was large. A library holding NaN or inf
(or too large to square in float32) keeps the float32 path.
"""

from __future__ import annotations

import contextlib
import functools
import math
import threading
from concurrent.futures import ThreadPoolExecutor

import torch

__all__ = ["PreparedLibrary", "QuantisedLibrary", "tiled_search", "takes_int8"]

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
#: The int8 path (module docstring) from this many library rows: below, the
#: float32 path is as fast or faster (docs/descriptors.md, "An int8
#: distance product").
_INT8_MIN_ROWS = 20_000
#: The int8 path at all (tests turn it off to compare).
_INT8_ENABLED = True
#: Descriptor lengths up to this keep every int8 product exact in float32
#: (``|a . b| <= D * 127^2 < 2^24``).
_INT8_MAX_DIM = 1024


@functools.cache
def _int8_available() -> bool:
    """Whether this CPU has int8 dot products torch's ``_int_mm`` uses
    (without them the int8 product is no faster than float32). Both are
    private torch functions: where a release lacks them, or the product
    fails, the float32 path runs."""
    try:
        if not torch.cpu._is_vnni_supported():
            return False
        a = torch.ones(17, 8, dtype=torch.int8)
        return bool((torch._int_mm(a, a.T.contiguous()) == 8).all())
    except (AttributeError, RuntimeError):
        return False


def _tile_layout(n: int) -> tuple[int, int, int]:
    """``(n_tiles, n_groups, width)`` of an ``n``-row library's tiles."""
    n_tiles = max(1, math.ceil(n / _TILE_ROWS))
    per_tile = math.ceil(n / n_tiles)
    n_groups = _TILE_GROUPS if per_tile >= 16 * _TILE_GROUPS else max(1, min(64, per_tile))
    return n_tiles, n_groups, math.ceil(per_tile / n_groups) * n_groups


def takes_int8(n_rows: int, dim: int, k: int, dtype: torch.dtype = torch.float32, n_queries: int | None = None) -> bool:
    """Whether a CPU search of a ``(n_rows, dim)`` library for ``k``
    neighbours (by ``n_queries`` queries at once, if given) takes the int8
    path on this machine."""
    return (_INT8_ENABLED and n_rows >= _INT8_MIN_ROWS and dim <= _INT8_MAX_DIM and dtype == torch.float32
            and _candidates(k) <= _tile_layout(n_rows)[1] and (n_queries is None or _large(n_queries))
            and _int8_available())


def _candidates(k: int) -> int:
    """``K'``: the candidates the int8 path keeps per query for ``k`` neighbours."""
    return max(2 * k, k + 16)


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
        n_tiles, self.n_groups, width = _tile_layout(n)
        flat = torch.zeros(dim + 1, n_tiles * width, dtype=library.dtype, device=library.device)
        flat[:dim, :n] = library.T * -2.0
        flat[dim, :] = float("inf")
        flat[dim, :n] = sq
        self.tiles = flat.view(dim + 1, n_tiles, width).permute(1, 0, 2).contiguous()
        self.width = width
        self._quantised: QuantisedLibrary | None = None
        self._lock = threading.Lock()

    def __getstate__(self) -> dict:
        # Pickled (to worker processes, with a classifier) without the lock
        # and the int8 form, which the first int8 search there rebuilds.
        state = self.__dict__.copy()
        del state["_lock"]
        state["_quantised"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.__dict__.setdefault("_quantised", None)  # pickled before the int8 path
        self._lock = threading.Lock()

    def quantised(self, k: int) -> QuantisedLibrary | None:
        """The int8 form of the library (built on first use) if a search for
        ``k`` neighbours takes the int8 path, else None."""
        lib = self.library
        if lib.device.type != "cpu" or not takes_int8(*lib.shape, k, lib.dtype):
            return None
        with self._lock:
            if self._quantised is None:
                self._quantised = QuantisedLibrary(self)
        return self._quantised if self._quantised.finite else None

    @property
    def flat(self) -> torch.Tensor:
        """``(D + 1, n_tiles * T)``: the tiles side by side (the torch path)."""
        t = self.tiles
        return t.permute(1, 0, 2).reshape(t.shape[1], -1)


def _quantise(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rows as int8 times a scale: ``(a, s, |x - s a|)`` (int8, and per row
    the scale and the norm of the rounding residual)."""
    # The smallest normal float as the least scale: a row of zeros, or one so
    # small that max|x| / 127 underflows, still divides to finite values.
    s = (x.abs().amax(1) / 127.0).clamp_min_(torch.finfo(x.dtype).tiny)
    a = torch.round(x / s[:, None]).clamp_(-127, 127)
    err = (x - a * s[:, None]).norm(dim=1)
    return a.to(torch.int8), s, err


class QuantisedLibrary:
    """A :class:`PreparedLibrary` centred and in int8, in the same tiles, with
    the per-column terms of the lower bound
    (:func:`~asas_torch.kernels.lower_bound_update`).

    Attributes:
        mean: ``(D,)`` the library mean (queries are centred on it too).
        tiles: ``(n_tiles, D, T)`` int8 rows, one column per library row.
        columns: ``(n_tiles, 4, T)`` float32: scale ``s``, residual norm
            plus slack ``|e_l| + rho |l'|``, norm of the int8 row times its
            scale ``|s b|``, and squared norm of the centred row times
            ``1 - rho`` (+inf in padding columns).
        rho: the relative float32 slack of the bounds: with the columns
            above, the kernel's bound is the exact one less
            ``rho (|q'| + |l'|)^2`` but for ``rho |q'|^2``, which the
            certificate subtracts.
        finite: whether every term is finite (a library holding NaN or inf,
            or too large to square in float32, keeps the float32 path).
    """

    def __init__(self, prepared: PreparedLibrary):
        lib = prepared.library.contiguous()
        n, dim = lib.shape
        self.rows, self.width, self.n_groups = lib, prepared.width, prepared.n_groups
        self.mean = lib.mean(0)
        centred = lib - self.mean
        a, s, err = _quantise(centred)
        n_tiles = prepared.tiles.shape[0]
        flat = torch.zeros(dim, n_tiles * prepared.width, dtype=torch.int8)
        flat[:, :n] = a.T
        self.tiles = flat.view(dim, n_tiles, prepared.width).permute(1, 0, 2).contiguous()
        sq = (centred * centred).sum(1)
        # Rounding in the centring, the bound's arithmetic and the direct
        # distances: a few ulps of (|q'| + |l'|)^2, and D for the sums (the
        # worst measured on adversarial data: 2.4 ulps). Per row, so that one
        # far row does not loosen every bound: (|q'| + |l'|)^2 = |q'|^2 +
        # 2 |q'| |l'| + |l'|^2, the middle term joins the residual's.
        self.rho = (256 + 4 * dim) * 2.0 ** -24
        cols = torch.zeros(4, n_tiles * prepared.width)
        cols[3] = float("inf")
        cols[0, :n], cols[2, :n] = s, s * a.float().norm(dim=1)
        cols[1, :n], cols[3, :n] = err + self.rho * sq.sqrt(), sq * (1.0 - self.rho)
        self.columns = cols.view(4, n_tiles, prepared.width).permute(1, 0, 2).contiguous()
        self.finite = bool(torch.isfinite(self.mean).all() and torch.isfinite(cols[:, :n]).all())


def tiled_search(queries: torch.Tensor, library: PreparedLibrary, vals: torch.Tensor, idx: torch.Tensor) -> None:
    """The CPU path: blocks of 64 queries (256 in large searches), each
    against the tiles in turn (one product, then the compiled merge into the
    running k smallest); the int8 path (module docstring) where it applies.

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
            sorted, and their library rows (ties: the lower row first; on
            the int8 path the direct distance less ``|q|^2``, ordered by the
            direct distance, then row).
    """
    # The int8 path in large searches only: they amortise building the int8
    # form (about 9 ms at 100,000 x 32, more than a 60-query float32 search).
    quantised = library.quantised(vals.shape[1]) if _large(queries.shape[0]) else None
    if quantised is None:
        _search_blocks(queries, _float32_block(library, vals, idx))
        return
    failed: list[torch.Tensor] = []
    _search_blocks(queries, _int8_block(quantised, vals, idx, failed))
    if failed:
        rows = torch.cat(failed)
        sub_vals, sub_idx = vals[rows], idx[rows]
        _search_blocks(queries[rows].contiguous(), _float32_block(library, sub_vals, sub_idx))
        vals[rows], idx[rows] = sub_vals, sub_idx


def _float32_block(library: PreparedLibrary, vals: torch.Tensor, idx: torch.Tensor):
    """A thread's search of query blocks on the float32 path (see :func:`_search_blocks`)."""
    from asas_torch.kernels import smallest_k_update  # Numba loads only when used

    def start(block: int, dim: int, dtype: torch.dtype):
        q_aug = torch.ones(block, dim + 1, dtype=dtype)
        tile = torch.empty(block, library.width, dtype=dtype)

        def search(q: torch.Tensor, s0: int) -> None:
            b = q.shape[0]
            qa, t_buf, v, i = q_aug[:b], tile[:b], vals[s0:s0 + b], idx[s0:s0 + b]
            qa[:, :dim] = q
            v.fill_(float("inf"))
            for t in range(library.tiles.shape[0]):
                torch.mm(qa, library.tiles[t], out=t_buf)
                smallest_k_update(t_buf, t * library.width, library.n_groups, v, i)

        return search

    return start


def _int8_block(quantised: QuantisedLibrary, vals: torch.Tensor, idx: torch.Tensor, failed: list):
    """A thread's search of query blocks on the int8 path; the rows that fail
    the certificate are appended to ``failed``."""
    from asas_torch.kernels import lower_bound_update, nearest_candidates

    k = vals.shape[1]
    kp = _candidates(k)
    lock = threading.Lock()

    def start(block: int, dim: int, dtype: torch.dtype):
        prod = torch.empty(block, quantised.width, dtype=torch.int32)
        bounds = torch.empty(block, kp)
        cand = torch.empty(block, kp, dtype=torch.int64)
        d2 = torch.empty(block, k)

        def search(q: torch.Tensor, s0: int) -> None:
            b = q.shape[0]
            p, lo, c, d, i = prod[:b], bounds[:b], cand[:b], d2[:b], idx[s0:s0 + b]
            centred = q - quantised.mean
            a, scale, err = _quantise(centred)
            q_norm = centred.norm(dim=1)
            terms = (scale, q_norm, err)
            lo.fill_(float("inf"))
            c.zero_()  # valid rows even where no bound is kept (a NaN query fails below)
            for t in range(quantised.tiles.shape[0]):
                torch._int_mm(a, quantised.tiles[t], out=p)
                lower_bound_update(p, t * quantised.width, quantised.n_groups, terms,
                                   tuple(quantised.columns[t]), lo, c)
            nearest_candidates(quantised.rows, q.contiguous(), c, d, i)
            # Expanded form of the output: the direct distance less |q|^2.
            vals[s0:s0 + b] = d - (q * q).sum(1, keepdim=True)
            kth = d[:, k - 1]
            q_sq = q_norm * q_norm
            # Written so that a NaN anywhere fails the certificate.
            certified = lo[:, kp - 1] - quantised.rho * (q_sq + kth) > kth - q_sq
            bad = (~certified).nonzero().flatten()
            if len(bad):
                with lock:
                    failed.append(bad + s0)

        return search

    return start


def _large(m_rows: int) -> bool:
    """Whether a search of ``m_rows`` queries is large: at least
    ``_LARGE_BLOCKS_PER_THREAD`` blocks of ``_LARGE_BLOCK_ROWS`` per thread."""
    return m_rows >= _LARGE_BLOCK_ROWS * _LARGE_BLOCKS_PER_THREAD * max(1, torch.get_num_threads())


def _search_blocks(queries: torch.Tensor, start) -> None:
    """Blocks of queries searched by ``start(block, dim, dtype)``'s function
    ``search(block_queries, first_row)``, one per thread, whose buffers it
    allocates once; on the threads torch would use (see :func:`tiled_search`)."""
    m_rows, dim = queries.shape
    block = min(m_rows, _LARGE_BLOCK_ROWS if _large(m_rows) else _BLOCK_ROWS)
    starts = iter(range(0, m_rows, block))
    lock = threading.Lock()

    def work() -> None:
        search = start(block, dim, queries.dtype)
        while True:
            with lock:
                s0 = next(starts, None)
            if s0 is None:
                return
            search(queries[s0:s0 + block], s0)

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
