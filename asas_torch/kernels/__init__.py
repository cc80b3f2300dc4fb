"""Fused CPU kernels (Numba): the per-pixel stages that follow the filtering
of the descriptors, and the k-NN selection, as one compiled pass each.

This is the public interface; the kernels live in :mod:`.hog`, :mod:`.gabor`,
:mod:`.textons` and :mod:`.select` (shared options in :mod:`._common`),
which are imported (and Numba with it) only when a kernel is first called, so
``import asas_torch`` stays light. :func:`fused_cpu` says whether a tensor
takes them: on the CPU and not tracked by autograd; everything else takes
the torch ops, which stay the definition (any device, differentiable), and
the tests check the kernels against them (docs/descriptors.md).

- :func:`hog_histograms`: HOG gradients, magnitudes and binning (:func:`hog_histograms_banded`:
  with the resize's row pass); :func:`hog_finish`: constant cells and rotational invariance.
- :func:`gabor_mean_magnitudes`: GIST's recombination of separable Gabor responses.
- :func:`mr8_texton_histograms`: MR8 maxima, nearest texton and counts.
- :func:`smallest_k_update`: the exact running top-k of the k-NN, one distance tile at a time.
"""

from __future__ import annotations

import torch

__all__ = ["fused_cpu", "hog_histograms", "hog_histograms_banded", "banded_rows_apply", "hog_finish", "gabor_mean_magnitudes", "mr8_texton_histograms", "smallest_k_update"]


def fused_cpu(t: torch.Tensor) -> bool:
    """Whether ``t`` takes the fused CPU kernels: on the CPU and not tracked
    by autograd."""
    return t.device.type == "cpu" and not (torch.is_grad_enabled() and t.requires_grad)


def hog_histograms(*args, **kwargs):
    """See :func:`asas_torch.kernels.hog.hog_histograms`."""
    from .hog import hog_histograms as kernel

    return kernel(*args, **kwargs)


def hog_histograms_banded(*args, **kwargs):
    """See :func:`asas_torch.kernels.hog.hog_histograms_banded`."""
    from .hog import hog_histograms_banded as kernel

    return kernel(*args, **kwargs)


def banded_rows_apply(*args, **kwargs):
    """See :func:`asas_torch.kernels.hog.banded_rows_apply`."""
    from .hog import banded_rows_apply as kernel

    return kernel(*args, **kwargs)


def hog_finish(*args, **kwargs):
    """See :func:`asas_torch.kernels.hog.hog_finish`."""
    from .hog import hog_finish as kernel

    return kernel(*args, **kwargs)


def gabor_mean_magnitudes(*args, **kwargs):
    """See :func:`asas_torch.kernels.gabor.gabor_mean_magnitudes`."""
    from .gabor import gabor_mean_magnitudes as kernel

    return kernel(*args, **kwargs)


def mr8_texton_histograms(*args, **kwargs):
    """See :func:`asas_torch.kernels.textons.mr8_texton_histograms`."""
    from .textons import mr8_texton_histograms as kernel

    return kernel(*args, **kwargs)


def smallest_k_update(*args, **kwargs):
    """See :func:`asas_torch.kernels.select.smallest_k_update`."""
    from .select import smallest_k_update as kernel

    return kernel(*args, **kwargs)
