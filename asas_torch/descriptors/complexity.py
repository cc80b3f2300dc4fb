"""Operation counts per cell: the thesis's 3.4.2 method, and what we run.

The thesis counts a 2-D filtering of an ``M x N`` image with an ``m x n``
window as ``M N m n`` operations and sums over the filters of a descriptor
(its printed figures: HOG 19,998, GIST 20,520,000, Textons 93,600,000 for
"one image", where the GIST and Textons sums count one filter per scale or
per filter group rather than every orientation). :func:`thesis_ops` applies
the same formula to a descriptor as configured here, counting every filter;
:func:`implemented_ops` estimates the multiply-adds of the path we actually
run (direct convolution, or FFT with ``5 n log2 n`` per complex transform of
``n`` points).
"""

from __future__ import annotations

import numpy as np

import math

__all__ = ["THESIS_OPS", "thesis_ops", "implemented_ops", "complexity_rows"]

#: The thesis's own totals (3.4.2), as printed.
THESIS_OPS = {"hog": 19_998, "gist": 20_520_000, "textons": 93_600_000}


def _fft_flops(n0: int, n1: int) -> float:
    n = n0 * n1
    return 5.0 * n * math.log2(n)


def thesis_ops(descriptor, cell_size: int = 50) -> int:
    """``sum over filters of M N m n`` for ``descriptor`` on a square cell."""
    name = descriptor.name
    if name == "hog":
        from .hog import hog_scale_sizes

        return sum(2 * 3 * m * m for m in hog_scale_sizes(cell_size, descriptor.scales, descriptor.resize))
    if name == "gist":
        return sum(s.kernels.shape[0] * cell_size**2 * s.side**2 for s in descriptor._bank)
    if name == "textons":
        k = descriptor.mr8.kernels
        n_resp = descriptor.textons.shape[1]
        # plus the nearest-texton search: an n_resp-dimensional distance per pixel and texton
        return k.shape[0] * cell_size**2 * k.shape[-1] ** 2 + cell_size**2 * descriptor.n_textons * n_resp
    raise ValueError(f"thesis_ops: unknown descriptor {name!r}")


def implemented_ops(descriptor, cell_size: int = 50) -> int:
    """Estimated floating-point operations per cell of the path we run."""
    from .filters import fft_size

    name = descriptor.name
    n = cell_size
    if name == "hog":
        from .hog import hog_scale_sizes

        from .filters import resize_matrix

        sizes = hog_scale_sizes(n, descriptor.scales, descriptor.resize)
        resized = [m for m in sizes if m != n]  # a scale at the cell's own size is not resized
        # Both passes of the resize (CPU kernel) multiply only each row's
        # non-zero band: the rows of the cell (m x n outputs), then the
        # columns of that (m x m outputs).
        nonzero = {m: int(np.count_nonzero(resize_matrix(n, m))) for m in resized}
        rows = sum(2 * n * nonzero[m] for m in resized)
        columns = sum(2 * m * nonzero[m] for m in resized)
        grads = sum(12 * m * m for m in sizes)  # 2 differences, magnitude, binning
        return int(columns + rows + grads)
    if name == "gist":
        from .gist import _path

        total = 0.0
        for s in descriptor._bank:
            k = s.kernels.shape[0]
            path = _path(descriptor.conv)
            col0_real, last_real = s.real_factors()  # zero products skipped
            if path == "banded":  # per row: the padded columns, then the outputs, each kernel's taps only
                from asas_torch.kernels.gabor import padded_taps

                u = k // 2 + 1
                taps = padded_taps(s.side)  # zero taps up to a multiple of 4
                col = (2 * u - col0_real) * taps  # per padded pixel (pad more columns)
                row = (4 * u - 2 * col0_real - 2 * last_real) * taps
                total += 2 * (col * n * (n + taps - 1) + row * n * n) + 10 * k * n * n
            elif path == "direct":
                total += 2 * 2 * k * n * n * s.side**2  # real + imaginary, multiply-add
            elif path == "separable":
                u = k // 2 + 1  # unique orientations (theta, pi - theta share)
                # column pass (real cell, complex kernel), then row pass (complex x complex)
                col = (2 * u - col0_real) * n**3
                row = (4 * u - 2 * col0_real - 2 * last_real) * n**3
                total += 2 * (col + row) + 10 * k * n * n
            else:
                f = fft_size(n + 2 * s.radius)
                total += _fft_flops(f, f) + k * (6 * f * f + _fft_flops(f, f) * (1 + n / f) / 2)
        return int(total)
    if name == "textons":
        kern = descriptor.mr8.kernels
        nn = 2 * n * n * descriptor.n_textons * descriptor.textons.shape[1]
        path, bank = descriptor.mr8.fused_path(n, n, descriptor.filtering)
        if path == "parity":  # the fused CPU path's GEMMs, then each filter's one or two parts combined, abs, max
            return int(bank.flops_per_cell() + 4 * kern.shape[0] * n * n + nn)
        if path == "mirror":  # the fused CPU path over the mirror period: every transform point is read
            p, q = bank.size
            fft = _fft_flops(p, q) + bank.n_channels * (6 * p * q + _fft_flops(p, q))
            return int(fft + 4 * kern.shape[0] * n * n + nn)  # + the views combined, abs, max per filter
        f = fft_size(n + 2 * (kern.shape[-1] // 2))
        packed = (kern.shape[0] + 1) // 2
        fft = _fft_flops(f, f) + packed * (6 * f * f + _fft_flops(f, f) * (1 + n / f) / 2)
        return int(fft + nn)
    raise ValueError(f"implemented_ops: unknown descriptor {name!r}")


def complexity_rows(descriptors: dict, cell_size: int = 50, measured: dict | None = None) -> list[dict]:
    """One row per descriptor: thesis figure, thesis method here, our estimate, measured cells/s."""
    rows = []
    for name, d in descriptors.items():
        rows.append(
            {
                "descriptor": name,
                "thesis_printed": THESIS_OPS.get(name),
                "thesis_method_ops": thesis_ops(d, cell_size),
                "implemented_flops": implemented_ops(d, cell_size),
                "cells_per_s": (measured or {}).get(name),
            }
        )
    return rows
