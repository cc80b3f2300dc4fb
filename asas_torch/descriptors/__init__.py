"""Texture descriptors as batched, fixed filter banks: HOG, GIST, MR8 Textons.

Every descriptor maps ``(B, 1, h, w)`` float32 cells in [0, 1] to
``(B, out_dim)`` (24 for HOG and GIST at the default sigmas, 32 for Textons) and exists as a function and an ``nn.Module``:

>>> import torch
>>> from asas_torch.descriptors import HOG, GIST, Textons, build_descriptor
>>> HOG(ri="local")(torch.rand(2, 1, 50, 50)).shape
torch.Size([2, 24])

Build them from a config with :func:`build_descriptor`; stream large sets of
cells with :func:`describe`. See ``docs/descriptors.md``.
"""

from ._base import Descriptor, tile_cells
from ._checks import DescriptorInputError, NotFittedError
from .gist import GIST, gist
from .hog import HOG, hog
from .registry import DESCRIPTORS, build_descriptor, describe, register_descriptor
from .rotation import mirror_symmetric, rotate_invariant
from .textons import MR8, TextonDictionary, Textons, mr8_responses, texton_histogram

__all__ = [
    "Descriptor",
    "DescriptorInputError",
    "NotFittedError",
    "HOG",
    "hog",
    "GIST",
    "gist",
    "Textons",
    "TextonDictionary",
    "MR8",
    "mr8_responses",
    "texton_histogram",
    "rotate_invariant",
    "mirror_symmetric",
    "tile_cells",
    "DESCRIPTORS",
    "build_descriptor",
    "describe",
    "register_descriptor",
]
