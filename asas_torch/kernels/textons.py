"""Fused CPU kernels (Numba) of the MR8 textons: the maximum responses over
the orientations, the nearest texton and the histogram, in one pass per cell.

:func:`mr8_texton_histograms` reads the padded FFT outputs (one real filter
per transform); :func:`mr8_mirror_histograms` the transforms over the mirror
period, each read at four mirrored positions
(:mod:`asas_torch.descriptors.mirror_fft`); :func:`mr8_parity_histograms`
the parity parts of the filters on the cell
(:mod:`asas_torch.descriptors.mirror_parity`), one or two summed per filter.
"""

from __future__ import annotations

from functools import lru_cache

import numba
import numpy as np
import torch

from ._common import OPTS, run

__all__ = ['mr8_texton_histograms', 'mr8_mirror_histograms', 'mr8_parity_histograms']


@numba.njit(**OPTS)
def _cell_textons(raw, c, row0, col0, h, w, n_oriented, n_orient, textons, half_sq, resp, best, label, out):
    # pragma: no cover - compiled
    # raw: (B, C, H, W, 2) float view of the packed complex responses; real
    # filter q is part q % 2 of channel q // 2. resp: (D, h * w) scratch, the
    # cell's MR8 responses pixel by pixel; best, label: (h * w,).
    d_count = textons.shape[1]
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
    _nearest_counts(resp, npx, textons, half_sq, best, label, out[c])


@numba.njit(**OPTS)
def _nearest_counts(resp, npx, textons, half_sq, best, label, counts):
    # pragma: no cover - compiled
    # Nearest texton: argmin_k |t_k|^2 / 2 - r . t_k (|r|^2 is common to all
    # k); a strictly smaller distance replaces, so ties keep the lower k.
    k_count, d_count = textons.shape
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
        counts[label[j]] += 1.0


@numba.njit(**OPTS)
def _textons_serial(raw, row0, col0, h, w, n_oriented, n_orient, textons, half_sq, out):
    # pragma: no cover - compiled
    d = textons.shape[1]
    resp = np.empty((d, h * w), raw.dtype)
    best = np.empty(h * w, raw.dtype)
    label = np.zeros(h * w, np.int32)
    for c in range(out.shape[0]):
        _cell_textons(raw, c, row0, col0, h, w, n_oriented, n_orient, textons, half_sq, resp, best, label, out)


@numba.njit(parallel=True, **OPTS)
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
    if n_oriented % 2:
        raise ValueError(f"mr8_texton_histograms: expected an even number of oriented filters, got {n_oriented}")
    t, half_sq, out, counts = _prepare("mr8_texton_histograms", raw, textons, out)
    run(_textons_serial, _textons_parallel, raw.shape[0], raw, rows.start, cols.start, h, w, n_oriented, n_orient,
         t, half_sq, counts)
    counts /= raw.dtype.type(h * w)
    return out


def _prepare(name, raw, textons, out, n_cells=None):
    """The textons in ``raw``'s precision, half their squared norms, and the
    zeroed ``(B, k)`` result (``out`` checked, or a new one) with its numpy
    view; ``B``: ``n_cells``, by default ``raw``'s first axis."""
    t = textons.detach().to("cpu", torch.float64 if raw.dtype == np.float64 else torch.float32).contiguous().numpy()
    half_sq = (0.5 * (t * t).sum(1)).astype(t.dtype)
    b = raw.shape[0] if n_cells is None else n_cells
    if out is None:
        out = torch.zeros((b, t.shape[0]), dtype=torch.float64 if raw.dtype == np.float64 else torch.float32)
    if out.shape != (b, t.shape[0]) or not out.is_contiguous() or out.numpy().dtype != raw.dtype:
        raise ValueError(f"{name}: out must be a contiguous {(b, t.shape[0])} tensor "
                         f"of {raw.dtype}, got {tuple(out.shape)} {out.dtype}")
    counts = out.numpy()
    counts[:] = 0.0
    return t, half_sq, out, counts


# --------------------------------------------------------------------------
# Over the mirror period (asas_torch.descriptors.mirror_fft)
# --------------------------------------------------------------------------


@numba.njit(**OPTS)
def _cell_mirror(rows, c, h, w, tr, grp, signed, va, vb, wa, wb, textons, half_sq, resp, views, fold, best, label,
                 out):
    # pragma: no cover - compiled
    # rows: (B, C, P, 2 Q) float view of the transforms over the mirror
    # period, each row (re, im) interleaved; transform t is part t % 2 of
    # channel t // 2. Filter f (sorted by transform) is wa[f] * view va[f] +
    # wb[f] * view vb[f] of transform tr[f], views (i, j), (-i, j), (i, -j),
    # (-i, -j) modulo (P, Q); it goes to MR8 response grp[f], signed or as
    # the maximum of |.|. views: (2, 4, w) scratch, the four views of one
    # row of a channel, split into real and imaginary parts: copied from the
    # flat interleaved row into 1-D rows, which vectorises (measured 3x
    # faster than through strided (B, C, P, Q, 2) views); two views per
    # filter measured 1.15x faster than four weights.
    # fold: (w,) scratch: the maximum over orientations goes out of place
    # (into fold, then copied back), which vectorises; in place LLVM kept it
    # scalar (vmaxss; measured on AVX2, Numba 0.68). resp, best, label as in
    # _cell_textons.
    p, q2 = rows.shape[2], rows.shape[3]
    n_filters = tr.shape[0]
    for g in range(resp.shape[0]):
        resp[g, :] = 0.0
    first = 0
    while first < n_filters:
        ch = tr[first] // 2
        last = first
        while last < n_filters and tr[last] // 2 == ch:
            last += 1
        for y in range(h):
            top = rows[c, ch, y]
            bottom = rows[c, ch, (p - y) % p]
            r0, i0, r1, i1 = views[0, 0], views[1, 0], views[0, 1], views[1, 1]
            r2, i2, r3, i3 = views[0, 2], views[1, 2], views[0, 3], views[1, 3]
            for x in range(w):
                r0[x] = top[2 * x]
                i0[x] = top[2 * x + 1]
            for x in range(w):
                r1[x] = bottom[2 * x]
                i1[x] = bottom[2 * x + 1]
            r2[0], i2[0], r3[0], i3[0] = top[0], top[1], bottom[0], bottom[1]
            for x in range(1, w):
                r2[x] = top[q2 - 2 * x]
                i2[x] = top[q2 - 2 * x + 1]
            for x in range(1, w):
                r3[x] = bottom[q2 - 2 * x]
                i3[x] = bottom[q2 - 2 * x + 1]
            base = y * w
            for f in range(first, last):
                dst = resp[grp[f], base:base + w]
                a, b = views[tr[f] % 2, va[f]], views[tr[f] % 2, vb[f]]
                ka, kb = wa[f], wb[f]
                if signed[f]:
                    for x in range(w):
                        dst[x] = ka * a[x] + kb * b[x]
                else:
                    for x in range(w):
                        v = abs(ka * a[x] + kb * b[x])
                        fold[x] = max(v, dst[x])
                    dst[:] = fold
        first = last
    _nearest_counts(resp, h * w, textons, half_sq, best, label, out[c])


@numba.njit(**OPTS)
def _mirror_serial(rows, h, w, tr, grp, signed, va, vb, wa, wb, textons, half_sq, out):
    # pragma: no cover - compiled
    resp = np.empty((textons.shape[1], h * w), rows.dtype)
    views = np.empty((2, 4, w), rows.dtype)
    fold = np.empty(w, rows.dtype)
    best = np.empty(h * w, rows.dtype)
    label = np.zeros(h * w, np.int32)
    for c in range(out.shape[0]):
        _cell_mirror(rows, c, h, w, tr, grp, signed, va, vb, wa, wb, textons, half_sq, resp, views, fold, best, label,
                     out)


@numba.njit(parallel=True, **OPTS)
def _mirror_parallel(rows, h, w, tr, grp, signed, va, vb, wa, wb, textons, half_sq, out):
    # pragma: no cover - compiled
    for c in numba.prange(out.shape[0]):
        resp = np.empty((textons.shape[1], h * w), rows.dtype)
        views = np.empty((2, 4, w), rows.dtype)
        fold = np.empty(w, rows.dtype)
        best = np.empty(h * w, rows.dtype)
        label = np.zeros(h * w, np.int32)
        _cell_mirror(rows, c, h, w, tr, grp, signed, va, vb, wa, wb, textons, half_sq, resp, views, fold, best, label,
                     out)


def _response_of(f: np.ndarray, n_oriented: int, n_orient: int) -> np.ndarray:
    """The MR8 response (Gaussian, LoG, max |edge| per scale, max |bar| per
    scale) that each filter ``f`` of the bank (order of
    :func:`asas_torch.descriptors.filters.mr8_bank`) goes to."""
    return np.where(f < n_oriented, 2 + f // n_orient, f - n_oriented)


@lru_cache(maxsize=16)
def _mirror_layout(transform: bytes, weights: bytes, n_oriented: int, n_orient: int, dtype: str) -> tuple:
    """The kernel's per-filter arrays, sorted by transform (built once per
    bank: ~80 us of NumPy that would otherwise run on every sub-batch):
    transform, MR8 response, signed, the two views each filter reads and
    their weights. ``transform`` / ``weights``: the bank's arrays as bytes
    (int64 ``(K,)``, float64 ``(K, 4)``), so they can key the cache."""
    tr = np.frombuffer(transform, np.int64)
    wts = np.frombuffer(weights, np.float64).reshape(len(tr), 4)
    f = np.arange(len(tr))
    order = np.argsort(tr, kind="stable")  # filters grouped by transform
    group = _response_of(f, n_oriented, n_orient)
    va, vb = np.zeros(len(tr), np.int64), np.zeros(len(tr), np.int64)
    wa, wb = np.zeros(len(tr), dtype), np.zeros(len(tr), dtype)
    for i, row in enumerate(wts[order]):
        used = np.flatnonzero(row)
        if not 1 <= len(used) <= 2:
            raise ValueError(f"mr8_mirror_histograms: filter {order[i]} reads {len(used)} views, expected 1 or 2")
        va[i], wa[i] = used[0], row[used[0]]
        vb[i], wb[i] = used[-1], (row[used[-1]] if len(used) == 2 else 0.0)
    return (np.ascontiguousarray(tr[order]), np.ascontiguousarray(group[order]),
            np.ascontiguousarray(f[order] >= n_oriented), va, vb, wa, wb)


def mr8_mirror_histograms(packed: torch.Tensor, h: int, w: int, transform: np.ndarray, weights: np.ndarray,
                          n_oriented: int, n_orient: int, textons: torch.Tensor,
                          out: torch.Tensor | None = None) -> torch.Tensor:
    """Texton histograms from the MR8 transforms over the mirror period.

    Args:
        packed: ``(B, C, P, Q)`` complex (read in place when contiguous), from
            :func:`asas_torch.descriptors.mirror_fft.correlate_mirror_packed`.
        h, w: the cells' size.
        transform, weights: ``(K,)`` and ``(K, 4)``: how each of the ``K``
            filters of the MR8 bank (order of
            :func:`asas_torch.descriptors.filters.mr8_bank`) is read from the
            transforms (:class:`asas_torch.descriptors.mirror_fft.MirrorBank`);
            each filter may read one or two of the four views.
        n_oriented, n_orient, textons, out: as for :func:`mr8_texton_histograms`.

    Returns:
        ``(B, k)`` histograms, as :func:`mr8_texton_histograms` gives them.
    """
    b, c, p, q = packed.shape
    rows = torch.view_as_real(packed.detach().resolve_conj().contiguous()).reshape(b, c, p, 2 * q).numpy()
    layout = _mirror_layout(np.ascontiguousarray(transform, np.int64).tobytes(),
                            np.ascontiguousarray(weights, np.float64).tobytes(), int(n_oriented), int(n_orient),
                            rows.dtype.str)
    t, half_sq, out, counts = _prepare("mr8_mirror_histograms", rows, textons, out)
    # Parallel from one cell per thread, not from the shared PARALLEL_MIN_CELLS:
    # a sub-batch here holds 5-11 cells (the FFT buffers are sized for the
    # cache), and one 50x50 cell is ~70 us of work; measured 1.4x faster per
    # cell end to end on 2 threads.
    run(_mirror_serial, _mirror_parallel, b, rows, h, w, *layout, t, half_sq, counts, min_cells=0)
    counts /= rows.dtype.type(h * w)
    return out


# --------------------------------------------------------------------------
# From the parity parts (asas_torch.descriptors.mirror_parity)
# --------------------------------------------------------------------------


@numba.njit(**OPTS)
def _cell_parity(comp, c, ia, ib, sa, sb, grp, signed, textons, half_sq, resp, fold, best, label, out):
    # pragma: no cover - compiled
    # comp: (C, B, h * w) the parity components; filter f is
    # sa[f] * comp[ia[f]] + sb[f] * comp[ib[f]], MR8 response grp[f], signed
    # or the maximum of |.| (out of place through fold, which vectorises:
    # see _cell_mirror). The loop is _cell_mirror's, written out in both:
    # one shared njit helper made the mirror kernel 10-25 % slower
    # (alternated, one thread: 378-415 against 332-350 us a cell; with
    # inline="always" 363-533 against 322-363), the parity one unchanged.
    # resp, best, label as in _cell_textons. (Tiles of
    # 256 or 512 pixels, to keep resp in the level-1 cache through the
    # nearest texton, measured no faster: 181-390 against 185-190 us a
    # cell, one thread.)
    npx = comp.shape[2]
    for g in range(resp.shape[0]):
        resp[g, :] = 0.0
    for f in range(ia.shape[0]):
        a, b = comp[ia[f], c], comp[ib[f], c]
        ka, kb = sa[f], sb[f]
        dst = resp[grp[f]]
        if signed[f]:
            for j in range(npx):
                dst[j] = ka * a[j] + kb * b[j]
        else:
            for j in range(npx):
                v = abs(ka * a[j] + kb * b[j])
                fold[j] = max(v, dst[j])
            dst[:] = fold
    _nearest_counts(resp, npx, textons, half_sq, best, label, out[c])


@numba.njit(**OPTS)
def _parity_serial(comp, ia, ib, sa, sb, grp, signed, textons, half_sq, out):
    # pragma: no cover - compiled
    npx = comp.shape[2]
    resp = np.empty((textons.shape[1], npx), comp.dtype)
    fold = np.empty(npx, comp.dtype)
    best = np.empty(npx, comp.dtype)
    label = np.zeros(npx, np.int32)
    for c in range(out.shape[0]):
        _cell_parity(comp, c, ia, ib, sa, sb, grp, signed, textons, half_sq, resp, fold, best, label, out)


@numba.njit(parallel=True, **OPTS)
def _parity_parallel(comp, ia, ib, sa, sb, grp, signed, textons, half_sq, out):
    # pragma: no cover - compiled
    npx = comp.shape[2]
    for c in numba.prange(out.shape[0]):
        resp = np.empty((textons.shape[1], npx), comp.dtype)
        fold = np.empty(npx, comp.dtype)
        best = np.empty(npx, comp.dtype)
        label = np.zeros(npx, np.int32)
        _cell_parity(comp, c, ia, ib, sa, sb, grp, signed, textons, half_sq, resp, fold, best, label, out)


def mr8_parity_histograms(components: torch.Tensor, parts: np.ndarray, signs: np.ndarray, n_oriented: int,
                          n_orient: int, textons: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """Texton histograms from the parity parts of the MR8 filters' responses.

    Args:
        components: ``(C, B, h, w)`` real, from
            :func:`asas_torch.descriptors.mirror_parity.parity_components`
            (read in place when contiguous).
        parts, signs: ``(K, 2)``: filter ``q`` of the MR8 bank (order of
            :func:`asas_torch.descriptors.filters.mr8_bank`) is
            ``signs[q, 0] * components[parts[q, 0]] + signs[q, 1] * components[parts[q, 1]]``
            (:class:`asas_torch.descriptors.mirror_parity.ParityBank`).
        n_oriented, n_orient, textons, out: as for :func:`mr8_texton_histograms`.

    Returns:
        ``(B, k)`` histograms, as :func:`mr8_texton_histograms` gives them.
    """
    c, b, h, w = components.shape
    comp = components.detach().contiguous().reshape(c, b, h * w).numpy()
    parts = np.asarray(parts, np.int64)
    if n_oriented % n_orient or parts.shape != (n_oriented + 2, 2) or parts.max() >= c:
        raise ValueError(f"mr8_parity_histograms: expected {n_oriented} oriented filters in groups of {n_orient} "
                         f"and 2 more, each summing parts of the {c} components; got parts of shape {parts.shape}")
    f = np.arange(n_oriented + 2)
    grp = _response_of(f, n_oriented, n_orient)
    sg = np.asarray(signs, comp.dtype)
    t, half_sq, out, counts = _prepare("mr8_parity_histograms", comp, textons, out, n_cells=b)
    # Parallel from one cell per thread, as for mr8_mirror_histograms (a
    # sub-batch holds a few cells, each ~100 us of work).
    run(_parity_serial, _parity_parallel, b, comp, np.ascontiguousarray(parts[:, 0]), np.ascontiguousarray(parts[:, 1]),
        np.ascontiguousarray(sg[:, 0]), np.ascontiguousarray(sg[:, 1]), grp, f >= n_oriented, t, half_sq, counts,
        min_cells=0)
    counts /= comp.dtype.type(h * w)
    return out
