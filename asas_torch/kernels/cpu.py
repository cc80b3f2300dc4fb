"""Fused CPU kernels (Numba) for the per-pixel stages of HOG, GIST and the
MR8 textons, and for the k-nearest selection of the k-NN classifier.

In eager torch a per-pixel stage is a chain of passes over the whole batch,
each one a trip through memory. HOG's (differences, magnitude, orientation,
bin index, scatter: about ten passes) held it near 40,000 cells/s on two
cores; GIST's (recombining the complex parts of each Gabor response, its
magnitude, the per-cell mean: about a dozen passes and two gathers) took
about half of GIST's time. Each kernel here does its stage in one pass per
cell, compiled by Numba, with the cells spread over the cores. The filtering
itself (GEMMs, FFTs, convolutions) stays in torch.

Threads: a kernel runs on ``torch.get_num_threads()`` cores, and serially
with one thread, so a forked worker (one torch thread) never starts a
thread pool.

HOG: binning without an arctangent. The orientation is folded into [0, 180) by
flipping ``(dx, dy)`` to the upper half-plane; the bin edges are
``beta_k = width / 2 + k * width`` (k = 0 .. n-1) and a folded gradient lies
at or above edge k iff ``cos(beta_k) * dy - sin(beta_k) * dx >= 0`` (the sign
of a 2-D cross product; both angles lie in [0, 180), so the test is exact up
to rounding at the edge itself). With ``T`` the sum of all magnitudes and
``S_k`` the sum of the magnitudes at or above edge k, bin k >= 1 holds
``S_{k-1} - S_k`` and bin 0 (which wraps around 180) holds
``T - S_0 + S_{n-1}``. Every sum is a branch-free reduction the compiler
vectorises, where a per-pixel ``hist[bin] += mag`` would not vectorise. The
sums are kept per cell in the input's dtype and combined in float64.

Borders are replicated (one-sided differences on the edge rows and columns),
exactly as :func:`asas_torch.descriptors.hog._gradients`.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numba
import numpy as np
import torch

__all__ = ["hog_histograms", "gabor_mean_magnitudes", "mr8_texton_histograms", "smallest_k_grouped"]

_OPTS = dict(cache=True, nogil=True, boundscheck=False, error_model="numpy",
             # Reassociation lets the reductions vectorise; no flag that
             # assumes finite values (inputs are checked finite upstream).
             fastmath={"reassoc", "contract", "nsz"})


@numba.njit(**_OPTS)
def _sub(a, b, out):  # pragma: no cover - compiled
    for j in range(out.shape[0]):
        out[j] = a[j] - b[j]


@numba.njit(**_OPTS)
def _cell_hist(f, n, cb, sb, dxs, dys, mags, dst, scale):  # pragma: no cover - compiled
    # One image, flat (m * n,) with rows of n -> dst[:K] = its K bins times
    # ``scale``. dxs, dys, mags: flat scratch of at least m * n.
    # The differences run over the whole image through shifted views, every
    # index a bare loop counter: an index like ``j - n`` makes Numba check
    # for negative (wrap-around) indices on each access, which kept this
    # pass scalar and three times slower.
    npx = f.shape[0]
    m = npx // n
    zero = f[0] - f[0]
    if m > 2:
        _sub(f[2 * n :], f[: npx - 2 * n], dys[n : npx - n])
    _sub(f[n : 2 * n], f[:n], dys[:n])  # replicated borders: one-sided
    _sub(f[npx - n : npx], f[npx - 2 * n : npx - n], dys[npx - n : npx])
    if n > 2:
        _sub(f[2:], f[: npx - 2], dxs[1 : npx - 1])  # row ends are fixed below
    for r in range(m):
        e = r * n
        dxs[e] = f[e + 1] - f[e]
        dxs[e + n - 1] = f[e + n - 1] - f[e + n - 2]
    total = zero
    for j in range(npx):
        dx = dxs[j]
        dy = dys[j]
        mg = math.sqrt(dx * dx + dy * dy)
        flip = (dy < 0) | ((dy == 0) & (dx < 0))
        dxs[j] = -dx if flip else dx
        dys[j] = -dy if flip else dy
        mags[j] = mg
        total += mg
    # S_k into dst[k]: four edges per pass over the pixels (a third faster
    # than one per pass: the pixels are read from memory half as often).
    k_count = cb.shape[0]
    k4 = k_count - k_count % 4
    for k in range(0, k4, 4):
        c0, c1, c2, c3 = cb[k], cb[k + 1], cb[k + 2], cb[k + 3]
        s0, s1, s2, s3 = sb[k], sb[k + 1], sb[k + 2], sb[k + 3]
        a0 = zero
        a1 = zero
        a2 = zero
        a3 = zero
        for j in range(npx):
            dy = dys[j]
            dx = dxs[j]
            mg = mags[j]
            a0 += mg if c0 * dy - s0 * dx >= 0 else zero
            a1 += mg if c1 * dy - s1 * dx >= 0 else zero
            a2 += mg if c2 * dy - s2 * dx >= 0 else zero
            a3 += mg if c3 * dy - s3 * dx >= 0 else zero
        dst[k], dst[k + 1], dst[k + 2], dst[k + 3] = a0, a1, a2, a3
    for k in range(k4, k_count):
        ck = cb[k]
        sk = sb[k]
        a0 = zero
        for j in range(npx):
            a0 += mags[j] if ck * dys[j] - sk * dxs[j] >= 0 else zero
        dst[k] = a0
    # Bin k = S_{k-1} - S_k, in place from the top (float64: the difference
    # of two sums; rounding can leave -1e-8 in an empty bin); bin 0 wraps.
    first = float(dst[0])
    last = float(dst[k_count - 1])
    for k in range(k_count - 1, 0, -1):
        dst[k] = max(float(dst[k - 1]) - float(dst[k]), 0.0) * scale
    dst[0] = max(float(total) - first + last, 0.0) * scale


@numba.njit(**_OPTS)
def _hog_serial(imgs, widths, cb, sb, scales, out):  # pragma: no cover - compiled
    # imgs: S flat (B, m_s * n_s) images, rows of widths[s].
    size = 0
    for s in range(len(imgs)):
        size = max(size, imgs[s].shape[1])
    dxs = np.empty(size, imgs[0].dtype)
    dys = np.empty(size, imgs[0].dtype)
    mags = np.empty(size, imgs[0].dtype)
    for i in range(out.shape[0]):
        for s in range(len(imgs)):
            _cell_hist(imgs[s][i], widths[s], cb, sb, dxs, dys, mags, out[i, s], scales[s])


@numba.njit(parallel=True, **_OPTS)
def _hog_parallel(imgs, widths, cb, sb, scales, out):  # pragma: no cover - compiled
    size = 0
    for s in range(len(imgs)):
        size = max(size, imgs[s].shape[1])
    for i in numba.prange(out.shape[0]):
        dxs = np.empty(size, imgs[0].dtype)
        dys = np.empty(size, imgs[0].dtype)
        mags = np.empty(size, imgs[0].dtype)
        for s in range(len(imgs)):
            _cell_hist(imgs[s][i], widths[s], cb, sb, dxs, dys, mags, out[i, s], scales[s])


#: Below this many cells the serial kernel is used (thread start-up costs
#: more than it saves).
_PARALLEL_MIN_CELLS = 32


def _run(serial, parallel, n_cells: int, *args) -> None:
    threads = min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)
    if threads > 1 and n_cells >= _PARALLEL_MIN_CELLS:
        numba.set_num_threads(threads)
        parallel(*args)
    else:
        serial(*args)


@lru_cache(maxsize=16)
def _edges(n_orientations: int, dtype: str):
    width = math.pi / n_orientations
    edges = width / 2 + width * np.arange(n_orientations)
    return np.cos(edges).astype(dtype), np.sin(edges).astype(dtype)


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
    _run(_hog_serial, _hog_parallel, out.shape[0], flat, widths, cb, sb, factors, out)
    return torch.from_numpy(out)


# --------------------------------------------------------------------------
# GIST: mean magnitude of the recombined separable Gabor responses
# --------------------------------------------------------------------------


@numba.njit(**_OPTS)
def _cell_gabor(prod, c, w, n, pair_hi, out):  # pragma: no cover - compiled
    u_count, h2, m2 = prod.shape
    h = h2 // 2
    m = m2 // 2
    zero = prod[0, 0, 0] - prod[0, 0, 0]
    x0 = c * w
    for u in range(u_count):
        s = zero
        p = zero
        paired = u >= 1 and u <= pair_hi
        for y in range(h):
            re_r = prod[u, y, x0 : x0 + w]  # Cr Yr
            re_i = prod[u, y, m + x0 : m + x0 + w]  # Cr Yi
            im_r = prod[u, h + y, x0 : x0 + w]  # Ci Yr
            im_i = prod[u, h + y, m + x0 : m + x0 + w]  # Ci Yi
            if paired:  # two loops, so each one is branch-free and vectorises
                for x in range(w):
                    a = re_r[x] - im_i[x]
                    b = im_r[x] + re_i[x]
                    s += math.sqrt(a * a + b * b)
                    a2 = re_r[x] + im_i[x]
                    b2 = im_r[x] - re_i[x]
                    p += math.sqrt(a2 * a2 + b2 * b2)
            else:
                for x in range(w):
                    a = re_r[x] - im_i[x]
                    b = im_r[x] + re_i[x]
                    s += math.sqrt(a * a + b * b)
        out[c, u] = s
        if paired:
            out[c, n - u] = p


@numba.njit(**_OPTS)
def _gabor_serial(prod, w, n, pair_hi, out):  # pragma: no cover - compiled
    for c in range(out.shape[0]):
        _cell_gabor(prod, c, w, n, pair_hi, out)


@numba.njit(parallel=True, **_OPTS)
def _gabor_parallel(prod, w, n, pair_hi, out):  # pragma: no cover - compiled
    for c in numba.prange(out.shape[0]):
        _cell_gabor(prod, c, w, n, pair_hi, out)


def gabor_mean_magnitudes(prod: torch.Tensor, n_cells: int, w: int, n_orientations: int) -> torch.Tensor:
    """Mean Gabor magnitudes from the column pass of the separable GIST path.

    Args:
        prod: ``(U, 2h, 2 n_cells w)`` products ``[[Cr Yr, Cr Yi], [Ci Yr, Ci Yi]]``
            of the unique orientations ``u = 0 .. n // 2`` (see
            :func:`asas_torch.descriptors.gist._separable_mean_magnitude`).
        n_cells, w: cells in the block and their width.
        n_orientations: ``n``; orientation ``n - u`` (``0 < u``, ``2u != n``)
            is the conjugate partner of ``u``.

    Returns:
        ``(n_cells, n)`` mean of ``|(Cr Yr - Ci Yi) + i (Ci Yr + Cr Yi)|`` for
        orientation ``u`` and of ``|(Cr Yr + Ci Yi) + i (Ci Yr - Cr Yi)|`` for
        its partner, over each cell.
    """
    x = prod.detach().contiguous().numpy()
    h = x.shape[1] // 2
    if x.shape[2] != 2 * n_cells * w:
        raise ValueError(f"gabor_mean_magnitudes: expected {2 * n_cells * w} columns, got {x.shape[2]}")
    pair_hi = (n_orientations - 1) // 2  # partners: u = 1 .. pair_hi
    out = np.zeros((n_cells, n_orientations), x.dtype)
    _run(_gabor_serial, _gabor_parallel, n_cells, x, w, n_orientations, pair_hi, out)
    return torch.from_numpy(out / x.dtype.type(h * w))


# --------------------------------------------------------------------------
# Textons: MR8 maximum responses, nearest texton and histogram in one pass
# --------------------------------------------------------------------------


@numba.njit(**_OPTS)
def _cell_textons(raw, c, row0, col0, h, w, n_oriented, n_orient, textons, half_sq, resp, best, label, out):
    # pragma: no cover - compiled
    # raw: (B, C, H, W, 2) float view of the packed complex responses; real
    # filter q is part q % 2 of channel q // 2. resp: (D, h * w) scratch, the
    # cell's MR8 responses pixel by pixel; best, label: (h * w,).
    k_count, d_count = textons.shape
    npx = h * w
    for g in range(2, d_count):
        for j in range(npx):
            resp[g, j] = 0.0
    for ch in range(n_oriented // 2):  # |edge| and |bar|: maxima over the orientations
        g0 = 2 + (2 * ch) // n_orient
        g1 = 2 + (2 * ch + 1) // n_orient
        for y in range(h):
            src = raw[c, ch, row0 + y]
            base = y * w
            for x in range(w):
                a = abs(src[col0 + x, 0])
                b = abs(src[col0 + x, 1])
                r0 = resp[g0, base + x]
                resp[g0, base + x] = a if a > r0 else r0
                r1 = resp[g1, base + x]
                resp[g1, base + x] = b if b > r1 else r1
    ch = n_oriented // 2  # the Gaussian (real part) and the LoG (imaginary part), signed
    for y in range(h):
        src = raw[c, ch, row0 + y]
        base = y * w
        for x in range(w):
            resp[0, base + x] = src[col0 + x, 0]
            resp[1, base + x] = src[col0 + x, 1]
    # Nearest texton: argmin_k |t_k|^2 / 2 - r . t_k (|r|^2 is common to all
    # k); a strictly smaller distance replaces, so ties keep the lower k.
    for j in range(npx):
        best[j] = np.inf
    if d_count == 8:  # the default bank (three scales): the dot product unrolled
        for k in range(k_count):
            t0, t1, t2, t3 = textons[k, 0], textons[k, 1], textons[k, 2], textons[k, 3]
            t4, t5, t6, t7 = textons[k, 4], textons[k, 5], textons[k, 6], textons[k, 7]
            hk = half_sq[k]
            for j in range(npx):
                dist = hk - (resp[0, j] * t0 + resp[1, j] * t1 + resp[2, j] * t2 + resp[3, j] * t3
                             + resp[4, j] * t4 + resp[5, j] * t5 + resp[6, j] * t6 + resp[7, j] * t7)
                better = dist < best[j]
                best[j] = dist if better else best[j]
                label[j] = k if better else label[j]
    else:
        for k in range(k_count):
            hk = half_sq[k]
            for j in range(npx):
                dist = hk
                for g in range(d_count):
                    dist -= resp[g, j] * textons[k, g]
                better = dist < best[j]
                best[j] = dist if better else best[j]
                label[j] = k if better else label[j]
    for j in range(npx):
        out[c, label[j]] += 1.0


@numba.njit(**_OPTS)
def _textons_serial(raw, row0, col0, h, w, n_oriented, n_orient, textons, half_sq, out):
    # pragma: no cover - compiled
    d = textons.shape[1]
    resp = np.empty((d, h * w), raw.dtype)
    best = np.empty(h * w, raw.dtype)
    label = np.zeros(h * w, np.int32)
    for c in range(out.shape[0]):
        _cell_textons(raw, c, row0, col0, h, w, n_oriented, n_orient, textons, half_sq, resp, best, label, out)


@numba.njit(parallel=True, **_OPTS)
def _textons_parallel(raw, row0, col0, h, w, n_oriented, n_orient, textons, half_sq, out):
    # pragma: no cover - compiled
    d = textons.shape[1]
    for c in numba.prange(out.shape[0]):
        resp = np.empty((d, h * w), raw.dtype)
        best = np.empty(h * w, raw.dtype)
        label = np.zeros(h * w, np.int32)
        _cell_textons(raw, c, row0, col0, h, w, n_oriented, n_orient, textons, half_sq, resp, best, label, out)


def mr8_texton_histograms(packed: torch.Tensor, rows: slice, cols: slice, n_oriented: int, n_orient: int,
                          textons: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """Texton histograms straight from the packed complex MR8 filter outputs.

    Args:
        packed: ``(B, C, H, W)`` complex; real filter ``q`` of the MR8 bank
            (order of :func:`asas_torch.descriptors.filters.mr8_bank`) is the
            real part (even ``q``) or imaginary part (odd ``q``) of channel
            ``q // 2``. Only ``[rows, cols]`` of each cell is used.
        rows, cols: the cell's pixels inside ``H x W`` (step 1).
        n_oriented: oriented filters (``2 * scales * n_orient``), then the
            Gaussian and the LoG.
        n_orient: orientations per scale.
        textons: ``(k, 2 + 2 * scales)`` centres, in the MR8 response order
            (Gaussian, LoG, max |edge| per scale, max |bar| per scale).

        out: optional contiguous ``(B, k)`` tensor of the input's float
            dtype to write into (a slice of one result buffer: a small result
            allocated between the large FFT temporaries of every sub-batch
            kept glibc from reusing their memory, measured 2.2 GB of RSS for
            2,048 cells instead of 0.5 GB).

    Returns:
        ``(B, k)`` histograms of the nearest texton of each pixel, summing to 1
        (the same as ``texton_histogram(MR8.reduce(responses), textons)``;
        ties go to the lower texton index, as with ``argmin``).
    """
    packed = packed.detach().resolve_conj()
    if not packed.is_contiguous() and packed.transpose(-1, -2).is_contiguous():
        # torch's FFT along the rows leaves them as the fastest axis; a
        # histogram does not care about the pixel order, so read the
        # transpose in place rather than copy (a transposing copy cost more
        # than the whole kernel).
        packed, rows, cols = packed.transpose(-1, -2), cols, rows
    raw = torch.view_as_real(packed.contiguous()).numpy()
    h, w = rows.stop - rows.start, cols.stop - cols.start
    t = textons.detach().to(torch.float64 if raw.dtype == np.float64 else torch.float32).contiguous().numpy()
    half_sq = (0.5 * (t * t).sum(1)).astype(t.dtype)
    if n_oriented % 2:
        raise ValueError(f"mr8_texton_histograms: expected an even number of oriented filters, got {n_oriented}")
    if out is None:
        out = torch.zeros((raw.shape[0], t.shape[0]), dtype=torch.float64 if raw.dtype == np.float64 else torch.float32)
    if out.shape != (raw.shape[0], t.shape[0]) or not out.is_contiguous() or out.numpy().dtype != raw.dtype:
        raise ValueError(f"mr8_texton_histograms: out must be a contiguous {(raw.shape[0], t.shape[0])} tensor "
                         f"of {raw.dtype}, got {tuple(out.shape)} {out.dtype}")
    counts = out.numpy()
    counts[:] = 0.0
    _run(_textons_serial, _textons_parallel, raw.shape[0], raw, rows.start, cols.start, h, w, n_oriented, n_orient,
         t, half_sq, counts)
    counts /= raw.dtype.type(h * w)
    return out


# --------------------------------------------------------------------------
# k-NN: the k smallest distances of a row, from its strided-group minima
# --------------------------------------------------------------------------


@numba.njit(**_OPTS)
def _kth_smallest(a, kk):  # pragma: no cover - compiled
    # In-place quickselect (Hoare partition, median-of-three pivot): the
    # kk-th smallest (0-based) of ``a``, no allocation.
    lo = 0
    hi = a.shape[0] - 1
    while lo < hi:
        mid = (lo + hi) // 2
        x, y, z = a[lo], a[mid], a[hi]
        if x > y:
            x, y = y, x
        if y > z:
            y = z
        if x > y:
            y = x
        pivot = y
        i = lo
        j = hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                t = a[i]
                a[i] = a[j]
                a[j] = t
                i += 1
                j -= 1
        if kk <= j:
            hi = j
        elif kk >= i:
            lo = i
        else:
            return a[kk]
    return a[kk]


@numba.njit(**_OPTS)
def _row_smallest(row, gmin, m, vals, idx, scratch):  # pragma: no cover - compiled
    # row: (G * m,) distances, column gi + j * G in group gi; gmin: (G,) the
    # group minima. Writes the k smallest (vals, idx), sorted, ties to the
    # lower column.
    k = vals.shape[0]
    n_groups = gmin.shape[0]
    for g in range(n_groups):
        scratch[g] = gmin[g]
    bound = _kth_smallest(scratch, k - 1)
    for j in range(k):
        vals[j] = np.inf
        idx[j] = -1
    for g in range(n_groups):
        if gmin[g] <= bound:
            for j in range(m):
                c = g + j * n_groups
                v = row[c]
                last = vals[k - 1]
                if v <= bound and (v < last or (v == last and c < idx[k - 1])):
                    p = k - 1
                    while p > 0 and (vals[p - 1] > v or (vals[p - 1] == v and idx[p - 1] > c)):
                        vals[p] = vals[p - 1]
                        idx[p] = idx[p - 1]
                        p -= 1
                    vals[p] = v
                    idx[p] = c


@numba.njit(**_OPTS)
def _smallest_serial(d, gmin, m, vals, idx):  # pragma: no cover - compiled
    scratch = np.empty(gmin.shape[1], d.dtype)
    for i in range(d.shape[0]):
        _row_smallest(d[i], gmin[i], m, vals[i], idx[i], scratch)


@numba.njit(parallel=True, **_OPTS)
def _smallest_parallel(d, gmin, m, vals, idx):  # pragma: no cover - compiled
    for i in numba.prange(d.shape[0]):
        scratch = np.empty(gmin.shape[1], d.dtype)
        _row_smallest(d[i], gmin[i], m, vals[i], idx[i], scratch)


def smallest_k_grouped(d: torch.Tensor, group_min: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` smallest entries of each row of ``d``, sorted, given the
    minima of its strided column groups.

    Args:
        d: ``(B, G * m)`` float32 (finite or +inf); column ``g + j * G`` is
            member ``j`` of group ``g``.
        group_min: ``(B, G)`` the minimum of each group, ``G >= k``.
        k: entries per row.

    Returns:
        ``(values, columns)``, ``(B, k)`` float32 and int64, smallest first;
        among equal values the lower column comes first.

    Every one of the ``k`` smallest lies at or below the ``k``-th smallest
    group minimum ``T`` (the ``k`` smallest minima are ``k`` entries no larger
    than ``T``), and so in a group whose minimum is at most ``T``. Per row:
    ``T`` by quickselect over the ``G`` minima, then only those groups'
    entries are examined, each kept by insertion into a sorted list of
    ``k``. That replaces a ``topk`` over the groups, a gather and a second
    ``topk`` (three passes, two of them allocating), measured 1.5x to 1.7x
    faster per query at 10,000 columns.
    """
    dn = d.detach().numpy()
    gm = group_min.detach().contiguous().numpy()
    n_groups = gm.shape[1]
    if dn.ndim != 2 or gm.shape[0] != dn.shape[0] or dn.shape[1] % n_groups or not 1 <= k <= n_groups:
        raise ValueError(f"smallest_k_grouped: d {dn.shape}, group minima {gm.shape} and k = {k} do not fit")
    if not dn.flags.c_contiguous:
        dn = np.ascontiguousarray(dn)
    vals = np.empty((dn.shape[0], k), dn.dtype)
    idx = np.empty((dn.shape[0], k), np.int64)
    _run(_smallest_serial, _smallest_parallel, dn.shape[0], dn, gm, dn.shape[1] // n_groups, vals, idx)
    return torch.from_numpy(vals), torch.from_numpy(idx)
