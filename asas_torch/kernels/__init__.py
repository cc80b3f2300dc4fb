"""Fused CPU kernels (Numba): the per-pixel stages of the descriptors (with
HOG's resize and GIST's filtering inside them), and the k-NN selection, as
one compiled pass each.

This is the public interface; the kernels live in :mod:`.hog`, :mod:`.gabor`,
:mod:`.textons` and :mod:`.select` (shared options in :mod:`._common`),
which are imported (and Numba with it) only when a kernel is first called, so
``import asas_torch`` stays light. :func:`fused_cpu` says whether a tensor
takes them: on the CPU and not tracked by autograd; everything else takes
the torch ops, which stay the definition (any device, differentiable), and
the tests check the kernels against them (docs/descriptors.md).

- :func:`hog_histograms`: HOG gradients, magnitudes and binning (:func:`hog_histograms_separable`:
  with both passes of the resize, banded); :func:`hog_finish`: constant cells, rotational invariance and
  mirror symmetry.
- :func:`gabor_banded_mean_magnitudes`: GIST's filtering and mean magnitudes, one scale, per cell;
  :func:`gabor_mean_magnitudes`: GIST's recombination of the separable GEMM path's Gabor responses.
- :func:`mr8_texton_histograms`: MR8 maxima, nearest texton and counts (:func:`mr8_mirror_histograms`:
  the same from transforms over the cell's mirror period, each read at four mirrored positions;
  :func:`mr8_parity_histograms`: from the filters' parity parts on the cell).
- :func:`smallest_k_update`: the exact running top-k of the k-NN, one distance tile at a time;
  :func:`lower_bound_update`: the same from a tile of int8 products, as lower bounds of the distances;
  :func:`nearest_candidates`: the k nearest of each query's candidates, by direct distances.
"""

from __future__ import annotations

import torch

__all__ = ["fused_cpu", "hog_histograms", "hog_histograms_separable", "banded_rows_apply", "hog_finish",
           "gabor_mean_magnitudes", "gabor_banded_mean_magnitudes", "mr8_texton_histograms", "mr8_mirror_histograms",
           "mr8_parity_histograms", "smallest_k_update", "lower_bound_update", "nearest_candidates"]


def fused_cpu(t: torch.Tensor) -> bool:
    """Whether ``t`` takes the fused CPU kernels: on the CPU and not tracked
    by autograd."""
    return t.device.type == "cpu" and not (torch.is_grad_enabled() and t.requires_grad)


#: Kernel -> the module that holds it, imported on first use (PEP 562).
_HOMES = {
    "hog_histograms": "hog",
    "hog_histograms_separable": "hog",
    "banded_rows_apply": "hog",
    "hog_finish": "hog",
    "gabor_mean_magnitudes": "gabor",
    "gabor_banded_mean_magnitudes": "gabor",
    "mr8_texton_histograms": "textons",
    "mr8_mirror_histograms": "textons",
    "mr8_parity_histograms": "textons",
    "smallest_k_update": "select",
    "lower_bound_update": "select",
    "nearest_candidates": "select",
}


def __getattr__(name: str):
    if name not in _HOMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    kernel = getattr(importlib.import_module(f".{_HOMES[name]}", __name__), name)
    globals()[name] = kernel  # later lookups skip this hook
    return kernel


def __dir__():
    return sorted(__all__)
