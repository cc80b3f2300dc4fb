"""Fusion of descriptors: HOG, GIST and Textons side by side in one vector.

The blocks differ in scale by orders of magnitude (HOG bins are mean
gradient magnitudes, GIST Gabor energies, Textons histogram shares), so a
plain concatenation lets one block decide every distance. Each block is
therefore scaled on the *training* cells (:meth:`Fused.fit`): every
dimension is standardised (training mean 0, standard deviation 1) and the
block divided by ``sqrt(block dimension)``, so each block carries the same
total variance whatever its length. The fitted means and deviations are
buffers (saved with a library).

Measured on the Mars cells (docs/results/features_sol_split.md): the fusion
is cheap beside its slowest part (GIST, about 180 cells/s on 2 cores) and
does not beat HOG alone on both sol splits, so the default stays HOG.

Example:
    >>> import torch
    >>> d = Fused(["hog", "gist"]).fit(torch.rand(8, 1, 50, 50))
    >>> d(torch.rand(3, 1, 50, 50)).shape
    torch.Size([3, 48])
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import torch

from ._base import Descriptor
from ._checks import NotFittedError
from .gist import GIST
from .hog import HOG
from .textons import Textons

__all__ = ["Fused", "FUSABLE"]

#: Descriptors a fusion may hold, by name (built here from their configs, so
#: the fusion does not go back through the registry that builds it).
FUSABLE: dict[str, type[Descriptor]] = {"hog": HOG, "gist": GIST, "textons": Textons}


class Fused(Descriptor):
    """Concatenation of descriptors with per-block scaling.

    Args:
        parts: names of the fused descriptors (each once, from
            :data:`FUSABLE`), in output order.
        base_config: the :class:`~asas_torch.config.DescriptorConfig` every
            part is built from (its ``name`` replaced by the part's); None
            uses the defaults.
    """

    name = "fused"

    def __init__(self, parts: Sequence[str] = ("hog", "gist", "textons"), base_config=None):
        from asas_torch.config import DescriptorConfig

        base = base_config if base_config is not None else DescriptorConfig()
        super().__init__()
        parts = [str(p) for p in parts]
        if not parts:
            raise ValueError("parts: a fused descriptor needs at least one part")
        bad = [p for p in parts if p not in FUSABLE]
        if bad:
            raise ValueError(f"parts: {', '.join(bad)} cannot be fused; allowed: {', '.join(FUSABLE)}")
        if len(set(parts)) != len(parts):
            raise ValueError(f"parts: each descriptor at most once, got {parts}")
        self.parts = parts
        self._base = base
        self.blocks = torch.nn.ModuleList(
            [FUSABLE[p].from_config(dataclasses.replace(base, name=p, parts=[])) for p in parts])
        self.out_dim = sum(b.out_dim for b in self.blocks)
        self.register_buffer("mean", torch.zeros(self.out_dim))
        self.register_buffer("scale", torch.ones(self.out_dim))
        self.register_buffer("fitted", torch.tensor(False))

    @property
    def min_size(self) -> int:
        return max(b.min_size for b in self.blocks)

    @property
    def is_fitted(self) -> bool:
        return bool(self.fitted) and all(b.is_fitted for b in self.blocks)

    @property
    def config(self):
        return dataclasses.replace(self._base, name="fused", parts=list(self.parts))

    @classmethod
    def from_config(cls, cfg) -> "Fused":
        return cls(cfg.parts, cfg)

    def _raw(self, cells: torch.Tensor) -> torch.Tensor:
        return torch.cat([b(cells).to(torch.float32) for b in self.blocks], dim=1)

    def fit(self, cells: torch.Tensor) -> "Fused":
        """Fit every part (Textons learn their dictionary) and the block
        scaling on training cells ``(N, 1, h, w)``; returns ``self``."""
        if cells.shape[0] < 2:
            raise ValueError("Fused.fit: need at least two training cells for the block scaling")
        for b in self.blocks:
            b.fit(cells)
        with torch.no_grad():
            raw = torch.cat([self._raw(cells[i : i + 2048]) for i in range(0, cells.shape[0], 2048)])
        mean, std = raw.mean(0), raw.std(0)
        # A constant dimension carries nothing: scale 0 rather than 1/0.
        inv = torch.where(std > 1e-12, 1.0 / std.clamp_min(1e-12), torch.zeros_like(std))
        start = 0
        for b in self.blocks:
            inv[start : start + b.out_dim] /= math.sqrt(b.out_dim)
            start += b.out_dim
        self.mean.copy_(mean)
        self.scale.copy_(inv)
        self.fitted.fill_(True)
        return self

    def _describe(self, cells: torch.Tensor) -> torch.Tensor:
        if not self.is_fitted:
            raise NotFittedError("Fused: call fit(training_cells) first (the block scaling is learned there)")
        return (self._raw(cells) - self.mean) * self.scale

    def _repr_fields(self):
        return dict(parts=self.parts)
