"""Fused CPU kernels (Numba) for the per-pixel stages of HOG, GIST and the
MR8 textons, and for the k-nearest selection of the k-NN classifier.

In eager torch a per-pixel stage is a chain of passes over the whole batch,
each one a trip through memory. HOG's (differences, magnitude, orientation,
bin index, scatter: about ten passes) held it near 40,000 cells/s on two
cores; GIST's (recombining the complex parts of each Gabor response, its
magnitude, the per-cell mean: about a dozen passes and two gathers) took
about half of GIST's time. Each kernel here does its stage in one pass per
cell, compiled by Numba, with the cells spread over the cores. MR8's
filtering (FFTs) stays in torch; HOG's resize and GIST's Gabor filtering
run inside their kernels, multiplying only the non-zero taps.

Threads: a kernel runs on ``torch.get_num_threads()`` cores, and serially
with one thread, so a forked worker (one torch thread) never starts a
thread pool.

HOG: binning without an arctangent. The orientation is folded into [0, 180);
the bin edges are ``beta_k = width / 2 + k * width`` (k = 0 .. n-1) and
``S_k``, the sum of the magnitudes at or above edge k, gives bin k >= 1 as
``S_{k-1} - S_k`` and bin 0 (which wraps around 180) as ``T - S_0 + S_{n-1}``
(``T`` the sum of all magnitudes). The edges are symmetric about 90 deg
(``beta_{n-1-k} = 180 - beta_k``), so only those at or below 90 are tested,
on ``(|dx|, |dy|)``: the orientation folded into [0, 90], at or above edge k
iff ``cos(beta_k) |dy| - sin(beta_k) |dx| >= 0`` (the sign of a 2-D cross
product, exact up to rounding at the edge itself). A pixel with
``dx * dy < 0`` has its orientation ``180 - folded`` in (90, 180): with
``U_k`` the magnitudes at or above edge k folded, ``B_k`` the same over such
pixels and ``T_Q`` their total, ``S_k = U_k - B_k + T_Q`` for the low edges
and ``S_k = T_Q - B_{n-1-k}`` for the high ones. Four low edges (all eight
sums) share one pass over the pixels: for 8 orientations one pass instead of
a flip pass and two of four edges (measured 8 % faster per kernel call).
Every sum is a branch-free reduction the compiler vectorises, where a
per-pixel ``hist[bin] += mag`` would not. The sums are kept per cell in the
input's dtype and combined in float64.

Borders are replicated (one-sided differences on the edge rows and columns),
exactly as :func:`asas_torch.descriptors.hog._gradients`.

:func:`hog_histograms_separable` also does HOG's resize, per cell while
it is in cache: the antialiased resize matrices have a few non-zero weights
per row (6, 14 and 24 of 50 for the 25, 12 and 8 px scales), so both
passes are banded row passes (the rows of the cell, then the columns, as
the rows of that result transposed; the result, the resized image
transposed, is binned with its two differences swapped). That
is 27,000 multiply-adds per 50x50 cell at sigmas 1, 2, 4 against the
100,000 of the column GEMM plus the banded row pass it replaced, and no
resized image goes through memory: 236,000-244,000 against
149,000-199,000 HOG cells/s (2 threads, 20,480 cells, one process per
variant, alternated; docs/descriptors.md, "Issue 15's targets").
"""

from __future__ import annotations

import math
from functools import lru_cache

import numba
import numpy as np
import torch

from ._common import OPTS, chunk, run

__all__ = ["hog_histograms", "hog_histograms_separable", "banded_rows_apply", "hog_finish", "RI_CODES"]

#: ``ri`` of :func:`hog_finish`, as in :func:`asas_torch.descriptors.rotate_invariant`.
RI_CODES = {"none": 0, "local": 1, "global": 2}


@numba.njit(**OPTS)
def _cell_hist(f, npx, n, cb, sb, dxs, dys, ups, bqs, dst, scale, transposed):  # pragma: no cover - compiled
    # One image, flat: f[:npx] with rows of n -> dst[:K] = its K bins times
    # ``scale``. dxs, dys: flat scratch of at least npx; ups, bqs: of the
    # padded edge count (cb). ``transposed``: f holds the image transposed;
    # its differences along a row are the image's vertical ones and the
    # other way round, so the two are swapped before the binning (every
    # pixel gets the same dx, dy as in the image itself).
    # The differences index with unsigned integers: Numba tests a signed
    # index that may be negative (``j - n``) for wrap-around on every access,
    # which kept this pass scalar and three times slower, and the shifted
    # views used before instead cost reference counting per view (250 ns per
    # image: 53 against 258 ns for an 8x8 image, 663 against 1,120 for 50x50).
    m = npx // n
    zero = f[0] - f[0]
    un, upx, u0, u1 = np.uint64(n), np.uint64(npx), np.uint64(0), np.uint64(1)
    for j in range(un, upx - un):
        dys[j] = f[j + un] - f[j - un]
    for j in range(u0, un):  # replicated borders: one-sided
        dys[j] = f[j + un] - f[j]
    for j in range(upx - un, upx):
        dys[j] = f[j] - f[j - un]
    for j in range(u1, upx - u1):  # row ends are fixed below
        dxs[j] = f[j + u1] - f[j - u1]
    for r in range(m):
        e = r * n
        dxs[e] = f[e + 1] - f[e]
        dxs[e + n - 1] = f[e + n - 1] - f[e + n - 2]
    if transposed:
        dxs, dys = dys, dxs
    # The edges at or below 90 deg, four per pass over the pixels, on the
    # orientation folded into [0, 90] (|dx|, |dy|); the pixels whose
    # orientation lies in (90, 180) (dx dy < 0) are summed apart, in ``b*``,
    # which gives the edges above 90 deg by symmetry (module docstring).
    total = zero
    second = zero  # T_Q
    low = cb.shape[0]
    for g in range(0, low, 4):
        c0, c1, c2, c3 = cb[g], cb[g + 1], cb[g + 2], cb[g + 3]
        s0, s1, s2, s3 = sb[g], sb[g + 1], sb[g + 2], sb[g + 3]
        u0 = u1 = u2 = u3 = b0 = b1 = b2 = b3 = t = tq = zero
        for j in range(npx):
            dx = dxs[j]
            dy = dys[j]
            mg = math.sqrt(dx * dx + dy * dy)
            mq = mg if dx * dy < 0 else zero
            ax = abs(dx)
            ay = abs(dy)
            t += mg
            tq += mq
            e0 = c0 * ay - s0 * ax >= 0
            e1 = c1 * ay - s1 * ax >= 0
            e2 = c2 * ay - s2 * ax >= 0
            e3 = c3 * ay - s3 * ax >= 0
            u0 += mg if e0 else zero
            u1 += mg if e1 else zero
            u2 += mg if e2 else zero
            u3 += mg if e3 else zero
            b0 += mq if e0 else zero
            b1 += mq if e1 else zero
            b2 += mq if e2 else zero
            b3 += mq if e3 else zero
        total, second = t, tq
        ups[g], ups[g + 1], ups[g + 2], ups[g + 3] = u0, u1, u2, u3
        bqs[g], bqs[g + 1], bqs[g + 2], bqs[g + 3] = b0, b1, b2, b3
    # S_k (the sum at or above edge k) into dst[k], then bin k = S_{k-1} -
    # S_k in place from the top (float64: differences of sums; rounding can
    # leave -1e-8 in an empty bin); bin 0 wraps: T - S_0 + S_{K-1}.
    k_count = dst.shape[0]
    n_low = (k_count + 1) // 2
    tq64 = float(second)
    for k in range(n_low):
        dst[k] = float(ups[k]) - float(bqs[k]) + tq64
    for k in range(n_low, k_count):
        dst[k] = tq64 - float(bqs[k_count - 1 - k])
    first = float(dst[0])
    last = float(dst[k_count - 1])
    for k in range(k_count - 1, 0, -1):
        dst[k] = max(float(dst[k - 1]) - float(dst[k]), 0.0) * scale
    dst[0] = max(float(total) - first + last, 0.0) * scale


@numba.njit(**OPTS)
def _hog_serial(imgs, widths, cb, sb, scales, out):  # pragma: no cover - compiled
    # imgs: S flat (B, m_s * n_s) images, rows of widths[s].
    size = 0
    for s in range(len(imgs)):
        size = max(size, imgs[s].shape[1])
    dxs = np.empty(size, imgs[0].dtype)
    dys = np.empty(size, imgs[0].dtype)
    ups = np.empty(cb.shape[0], imgs[0].dtype)
    bqs = np.empty(cb.shape[0], imgs[0].dtype)
    for i in range(out.shape[0]):
        for s in range(len(imgs)):
            _cell_hist(imgs[s][i], imgs[s].shape[1], widths[s], cb, sb, dxs, dys, ups, bqs, out[i, s], scales[s], False)


@numba.njit(parallel=True, **OPTS)
def _hog_parallel(imgs, widths, cb, sb, scales, out, n_chunks):  # pragma: no cover - compiled
    # Chunks of cells (run(chunked=True)), each allocating its scratch once:
    # per cell, the allocations cost 7-9 % of HOG's rate.
    size = 0
    for s in range(len(imgs)):
        size = max(size, imgs[s].shape[1])
    for c in numba.prange(n_chunks):
        dxs = np.empty(size, imgs[0].dtype)
        dys = np.empty(size, imgs[0].dtype)
        ups = np.empty(cb.shape[0], imgs[0].dtype)
        bqs = np.empty(cb.shape[0], imgs[0].dtype)
        start, stop = chunk(c, out.shape[0], n_chunks)
        for i in range(start, stop):
            for s in range(len(imgs)):
                _cell_hist(imgs[s][i], imgs[s].shape[1], widths[s], cb, sb, dxs, dys, ups, bqs, out[i, s], scales[s],
                           False)


@numba.njit(**OPTS)
def _rows_banded(t, tw, start, mw, mh, starts, first, weights, offset, taps, v):  # pragma: no cover - compiled
    # The row pass of one resized scale: v[i * mw + c] = sum_k W[i, k] *
    # t[(S[i] + k) * tw + start + c] for the mh output rows, from the cell's
    # column pass t (rows of tw: every scale side by side), S = starts[first:]
    # and W = weights[offset:] by rows of taps. The band of a row holds all
    # its non-zero weights (taps, a multiple of four; four per pass over the
    # row); unsigned indices and no views (see _cell_hist).
    u0, u1, u2, u3, u4 = np.uint64(0), np.uint64(1), np.uint64(2), np.uint64(3), np.uint64(4)
    utw, umw, ut = np.uint64(tw), np.uint64(mw), np.uint64(taps)
    ust, ufirst, uoff = np.uint64(start), np.uint64(first), np.uint64(offset)
    for i in range(u0, np.uint64(mh)):
        o = i * umw
        wk = uoff + i * ut
        for g in range(u0, ut, u4):
            w0, w1, w2, w3 = weights[wk + g], weights[wk + g + u1], weights[wk + g + u2], weights[wk + g + u3]
            b0 = (np.uint64(starts[ufirst + i]) + g) * utw + ust
            b1 = b0 + utw
            b2 = b1 + utw
            b3 = b2 + utw
            if g == u0:
                for c in range(u0, umw):
                    v[o + c] = w0 * t[b0 + c] + w1 * t[b1 + c] + w2 * t[b2 + c] + w3 * t[b3 + c]
            else:
                for c in range(u0, umw):
                    v[o + c] += w0 * t[b0 + c] + w1 * t[b1 + c] + w2 * t[b2 + c] + w3 * t[b3 + c]


@numba.njit(**OPTS)
def _transpose(src, rows, cols, dst):  # pragma: no cover - compiled
    # dst (cols x rows) = src (rows x cols) transposed, both flat.
    urows, ucols = np.uint64(rows), np.uint64(cols)
    for r in range(np.uint64(0), urows):
        for c in range(np.uint64(0), ucols):
            dst[c * urows + r] = src[r * ucols + c]


@numba.njit(**OPTS)
def _separable_cell(x, w, plan, starts, weights, cb, sb, u, ut, vt, dxs, dys, ups, bqs, dst, scales):  # pragma: no cover
    # plan[s] = (resized, m_h, m_w, row band: offset in starts, taps, offset
    # in weights, column band: the same three); a scale that is not resized
    # is the cell itself. Both passes of the resize are banded row passes:
    # the rows of x (u = R x, m_h x w), then, on u transposed (w x m_h), the
    # columns (vt = C u^T, m_w x m_h), binned as the transposed image it is
    # (_cell_hist's ``transposed``).
    h = x.shape[0] // w
    for s in range(plan.shape[0]):
        if plan[s, 0]:
            mh, mw = plan[s, 1], plan[s, 2]
            _rows_banded(x, w, 0, w, mh, starts, plan[s, 3], weights, plan[s, 5], plan[s, 4], u)
            _transpose(u, mh, w, ut)
            _rows_banded(ut, mh, 0, mh, mw, starts, plan[s, 6], weights, plan[s, 8], plan[s, 7], vt)
            _cell_hist(vt, mh * mw, mh, cb, sb, dxs, dys, ups, bqs, dst[s], scales[s], True)
        else:
            _cell_hist(x, h * w, w, cb, sb, dxs, dys, ups, bqs, dst[s], scales[s], False)


@numba.njit(**OPTS)
def _separable_serial(xs, w, plan, starts, weights, cb, sb, scales, size, out):  # pragma: no cover - compiled
    dt = xs.dtype
    u, ut, vt = np.empty(size, dt), np.empty(size, dt), np.empty(size, dt)
    dxs, dys = np.empty(size, dt), np.empty(size, dt)
    ups, bqs = np.empty(cb.shape[0], dt), np.empty(cb.shape[0], dt)
    for i in range(out.shape[0]):
        _separable_cell(xs[i], w, plan, starts, weights, cb, sb, u, ut, vt, dxs, dys, ups, bqs, out[i], scales)


@numba.njit(parallel=True, **OPTS)
def _separable_parallel(xs, w, plan, starts, weights, cb, sb, scales, size, out, n_chunks):  # pragma: no cover
    # Chunks of cells, as _hog_parallel.
    dt = xs.dtype
    for c in numba.prange(n_chunks):
        u, ut, vt = np.empty(size, dt), np.empty(size, dt), np.empty(size, dt)
        dxs, dys = np.empty(size, dt), np.empty(size, dt)
        ups, bqs = np.empty(cb.shape[0], dt), np.empty(cb.shape[0], dt)
        start, stop = chunk(c, out.shape[0], n_chunks)
        for i in range(start, stop):
            _separable_cell(xs[i], w, plan, starts, weights, cb, sb, u, ut, vt, dxs, dys, ups, bqs, out[i], scales)


@lru_cache(maxsize=64)
def _row_bands(key):
    # key: (shape, dtype, bytes) of each row matrix, so the cache follows the
    # matrices' contents (a module's buffers may be changed in place).
    # Row i's band starts at its first non-zero weight (moved left where it
    # would pass the last input row) and is ``taps`` long, the widest row's
    # span rounded up to a multiple of four: it holds every non-zero weight
    # of the row, the rest are the matrix's own zeros. None where a band
    # would be longer than the input (cells under four rows).
    bands = []
    for shape, dtype, data in key:
        r = np.frombuffer(data, dtype=dtype).reshape(shape)
        n = shape[1]
        nz = [np.flatnonzero(row) for row in r]
        span = max([int(z[-1] - z[0] + 1) for z in nz if z.size] or [1])
        taps = -(-span // 4) * 4
        if taps > n:
            return None
        starts = np.array([min(int(z[0]) if z.size else 0, n - taps) for z in nz], dtype=np.int64)
        weights = np.stack([r[i, st : st + taps] for i, st in enumerate(starts)])
        bands.append((starts, np.ascontiguousarray(weights), taps))
    return tuple(bands)


def banded_rows_apply(rows) -> bool:
    """Whether :func:`hog_histograms_separable` takes these resize matrices
    as bands (each row's non-zero band fits the input: cells of at least
    four rows, or columns, for the column matrices)."""
    return _row_bands(_key(rows)) is not None


def _key(rows):
    arrays = [np.ascontiguousarray(r.detach().numpy()) for r in rows]
    return tuple((a.shape, a.dtype.str, a.tobytes()) for a in arrays)


def hog_histograms_separable(cells, rows, cols, identity, n_orientations: int, scales) -> torch.Tensor:
    """Orientation histograms of every HOG scale with the whole resize done
    here, per cell while it is in cache: the row pass and the column pass
    are both banded (a row of a resize matrix has a few non-zero weights),
    so no GEMM and no intermediate image goes through memory.

    Args:
        cells: ``(B, h, w)`` CPU cells.
        rows, cols: the ``(m_h, h)`` row and ``(m_w, w)`` column matrix of
            each resized scale, in order (:func:`banded_rows_apply` must hold
            for both lists).
        identity: per scale, whether it is the cell itself (not resized).
        n_orientations, scales: as :func:`hog_histograms`.

    Returns:
        ``(B, S, K)``: :func:`hog_histograms` of the cells and of the images
        ``rows[k] @ cells @ cols[k].T``, to rounding.
    """
    rb, cbands = _row_bands(_key(rows)), _row_bands(_key(cols))
    if rb is None or cbands is None:
        raise ValueError("hog_histograms_separable: a band is longer than the cells (under four rows or columns)")
    x = np.ascontiguousarray(cells.detach().numpy())
    if x.shape[1] < 2 or x.shape[2] < 2 or len(rb) != len(cbands) or len(rb) != sum(not i for i in identity):
        raise ValueError(f"hog_histograms_separable: cells {x.shape[1:]} (at least 2x2), {len(rb)} row and "
                         f"{len(cbands)} column matrices for {sum(not i for i in identity)} resized scales")
    plan, starts, weights = [], [], []
    k = n_starts = n_weights = 0
    size = x.shape[1] * x.shape[2]
    for same in identity:
        if same:
            plan.append((0,) * 9)
            continue
        entry = [1, rb[k][1].shape[0], cbands[k][1].shape[0]]
        if entry[1] < 2 or entry[2] < 2:
            raise ValueError(f"hog_histograms_separable: resized images must be at least 2x2, got "
                             f"{entry[1]}x{entry[2]}")
        for st, wt, taps in (rb[k], cbands[k]):
            entry += [n_starts, taps, n_weights]
            starts.append(st)
            weights.append(wt.ravel())
            n_starts += st.shape[0]
            n_weights += wt.size
        plan.append(tuple(entry))
        size = max(size, entry[1] * x.shape[2], entry[1] * entry[2])
        k += 1
    dtype = x.dtype
    starts = np.concatenate(starts) if starts else np.zeros(1, np.int64)
    weights = np.concatenate(weights).astype(dtype) if weights else np.zeros(1, dtype)
    cb, sb = _edges(n_orientations, dtype.str)
    out = np.empty((x.shape[0], len(identity), n_orientations), dtype)
    run(_separable_serial, _separable_parallel, out.shape[0], x.reshape(x.shape[0], -1), x.shape[2],
        np.asarray(plan, np.int64), starts, weights, cb, sb, np.asarray(scales, np.float64), size, out, chunked=True)
    return torch.from_numpy(out)


@numba.njit(**OPTS)
def _finish(hist, constant_scale, ri, mirror, out):  # pragma: no cover - compiled
    # hist (B, S, K) -> out (B, S * K): a cell whose bins at constant_scale
    # are all zero (a constant cell, see the descriptor) is zeroed; then the
    # bins of each scale are rolled left by the first maximal bin (local) or
    # that of the sums over the scales (global, summed in scale order); with
    # mirror, bin k and bin -k mod K of each scale both become (a + b) * 0.5,
    # as descriptors.rotation.mirror_symmetric computes them.
    n_cells, n_scales, k_count = hist.shape
    for i in range(n_cells):
        h = hist[i]
        o = out[i]
        if constant_scale >= 0:
            nonzero = False
            for k in range(k_count):
                nonzero |= h[constant_scale, k] != 0
            if not nonzero:
                o[:] = 0
                continue
        shift = 0
        if ri == 2:
            best = h[0, 0]
            for k in range(k_count):
                total = h[0, k]
                for s in range(1, n_scales):
                    total += h[s, k]
                if k == 0 or total > best:
                    best = total
                    shift = k
        for s in range(n_scales):
            if ri == 1:
                shift = 0
                for k in range(1, k_count):
                    if h[s, k] > h[s, shift]:
                        shift = k
            base = s * k_count
            for k in range(k_count):
                j = k + shift
                o[base + k] = h[s, j - k_count if j >= k_count else j]
            if mirror:
                for k in range(1, (k_count + 1) // 2):
                    both = (o[base + k] + o[base + k_count - k]) * 0.5
                    o[base + k] = both
                    o[base + k_count - k] = both


def hog_finish(hist: torch.Tensor, constant_scale: int, ri: str, mirror: bool = False) -> torch.Tensor:
    """Zero the constant cells, apply rotational invariance and (``mirror``)
    mirror symmetry, in one pass.

    Args:
        hist: ``(B, S, K)`` CPU histograms (:func:`hog_histograms`).
        constant_scale: the scale whose all-zero bins mark a constant cell
            (the cell's own size), or -1 for none.
        ri: "none", "local" or "global" (ties: the first maximal bin).
        mirror: average each scale's bins with their reflection.

    Returns:
        ``(B, S * K)``: the same numbers as zeroing those cells, then
        :func:`asas_torch.descriptors.rotate_invariant` and ``flatten(1)``.
    """
    if ri not in RI_CODES:
        raise ValueError(f"ri={ri!r}: expected one of {', '.join(RI_CODES)}")
    h = np.ascontiguousarray(hist.detach().numpy())
    out = np.empty((h.shape[0], h.shape[1] * h.shape[2]), h.dtype)
    _finish(h, int(constant_scale), RI_CODES[ri], bool(mirror), out)
    return torch.from_numpy(out)


@lru_cache(maxsize=16)
def _edges(n_orientations: int, dtype: str):
    # The edges at or below 90 deg, padded to a multiple of four with an edge
    # only a zero gradient (weight zero) lies on: -|dy| - |dx| >= 0.
    width = math.pi / n_orientations
    edges = width / 2 + width * np.arange((n_orientations + 1) // 2)
    pad = -len(edges) % 4
    cos = np.concatenate([np.cos(edges), np.full(pad, -1.0)])
    sin = np.concatenate([np.sin(edges), np.full(pad, 1.0)])
    return cos.astype(dtype), sin.astype(dtype)


def hog_histograms(images, n_orientations: int, scales) -> torch.Tensor:
    """Orientation histograms of several images per cell, in one call.

    Args:
        images: ``S`` CPU tensors ``(B, m_s, n_s)`` of one float dtype (the
            cells at each HOG scale), each at least 2x2.
        n_orientations: bins ``K``.
        scales: ``S`` factors applied to each image's bins (``1 / (m_s n_s)``
            for the per-pixel mean, 1 for the sum).

    Returns:
        ``(B, S, K)`` magnitude sums per bin (times the factor), in the
        images' dtype. Same definition as the torch path of
        :mod:`asas_torch.descriptors.hog` (replicated borders, centralised
        bins, bin 0 wrapping around 180 deg, a gradient on an edge goes to
        the upper bin as with ``np.histogram``).
    """
    arrays = tuple(np.ascontiguousarray(t.detach().numpy()) for t in images)
    if not arrays:
        raise ValueError("hog_histograms: no images given")
    if len({a.dtype for a in arrays}) != 1 or len({a.shape[0] for a in arrays}) != 1:
        raise ValueError(f"hog_histograms: images must share dtype and batch size, got "
                         f"{[(a.dtype, a.shape) for a in arrays]}")
    if any(a.shape[1] < 2 or a.shape[2] < 2 for a in arrays):
        raise ValueError(f"hog_histograms: images must be at least 2x2, got {[a.shape[1:] for a in arrays]}")
    dtype = arrays[0].dtype
    cb, sb = _edges(n_orientations, dtype.str)
    factors = np.asarray(scales, dtype=np.float64)
    out = np.empty((arrays[0].shape[0], len(arrays), n_orientations), dtype)
    widths = np.asarray([a.shape[2] for a in arrays], dtype=np.int64)
    flat = tuple(a.reshape(a.shape[0], -1) for a in arrays)
    run(_hog_serial, _hog_parallel, out.shape[0], flat, widths, cb, sb, factors, out, chunked=True)
    return torch.from_numpy(out)
