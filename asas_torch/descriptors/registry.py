"""Build descriptors from their config, and stream big sets of cells through them.

The rest of the code asks for a descriptor by its config
(:func:`build_descriptor`), never by importing a class by hand.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import torch

from ._base import Descriptor
from .fused import Fused
from .gist import GIST
from .hog import HOG
from .textons import Textons

__all__ = ["DESCRIPTORS", "register_descriptor", "build_descriptor", "describe"]

#: name -> class with ``from_config(DescriptorConfig)``.
DESCRIPTORS: dict[str, type[Descriptor]] = {"hog": HOG, "gist": GIST, "textons": Textons, "fused": Fused}


def register_descriptor(name: str, cls: type[Descriptor]) -> None:
    """Make ``cls`` buildable as ``DescriptorConfig(name=name)``."""
    if not hasattr(cls, "from_config"):
        raise TypeError(f"register_descriptor: {cls.__name__} has no from_config(config)")
    DESCRIPTORS[name] = cls


def _as_config(config):
    from asas_torch.config import DescriptorConfig, from_dict, load_yaml

    if config is None:
        return DescriptorConfig()
    if isinstance(config, DescriptorConfig):
        return config
    if hasattr(config, "descriptor") and isinstance(config.descriptor, DescriptorConfig):
        return config.descriptor  # a whole Config
    if isinstance(config, (str, Path)):
        data = load_yaml(config)
        # A descriptor file (configs/descriptors/*.yaml) or a whole config.
        if isinstance(data.get("descriptor"), dict):
            data = data["descriptor"]
        return from_dict(DescriptorConfig, data, str(config))
    if isinstance(config, dict):
        return from_dict(DescriptorConfig, config, "descriptor config")
    raise TypeError(
        f"build_descriptor: expected a DescriptorConfig, a dict or a YAML path, got {type(config).__name__}"
    )


def build_descriptor(config=None) -> Descriptor:
    """The descriptor module a config describes.

    Args:
        config: a :class:`~asas_torch.config.DescriptorConfig`, a dict of its
            fields (validated strictly), a path to a YAML file (a descriptor
            file or a whole config with a ``descriptor:`` section), a whole
            :class:`~asas_torch.config.Config`, or None for the defaults.

    Returns:
        An ``nn.Module`` with ``out_dim``, ``config``, ``fit`` and ``is_fitted``.

    Example:
        >>> build_descriptor({"name": "gist", "ri": "global"}).out_dim
        24
    """
    cfg = _as_config(config)
    if cfg.name not in DESCRIPTORS:
        raise ValueError(f"descriptor.name={cfg.name!r} is not registered; expected one of {sorted(DESCRIPTORS)}")
    return DESCRIPTORS[cfg.name].from_config(cfg)


def describe(
    descriptor: Descriptor,
    cells: torch.Tensor | Iterable[torch.Tensor],
    chunk_size: int | None = None,
    progress: bool | None = None,
) -> torch.Tensor:
    """Descriptors of many cells, ``chunk_size`` cells at a time.

    Memory is bounded by the chunk, not by the number of cells: a tensor is
    sliced (no copy), an iterator of ``(b, 1, h, w)`` batches is consumed one
    batch at a time (re-chunked if a batch is larger than ``chunk_size``).

    Args:
        descriptor: a descriptor module (fitted, for Textons).
        cells: ``(N, 1, h, w)`` tensor, or an iterable of such tensors.
        chunk_size: cells per forward pass (default: the descriptor's config
            ``chunk_size``, 2048).
        progress: show a tqdm bar (None: only on a terminal).

    Returns:
        ``(N, out_dim)`` float32 descriptors, in input order.

    Example:
        >>> describe(build_descriptor({"name": "hog"}), torch.rand(10, 1, 50, 50), chunk_size=4).shape
        torch.Size([10, 24])
    """
    from tqdm.auto import tqdm

    if chunk_size is None:
        chunk_size = getattr(descriptor.config, "chunk_size", 2048)
    if not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"chunk_size: expected a positive integer, got {chunk_size!r}")
    batches = [cells] if isinstance(cells, torch.Tensor) else cells
    total = cells.shape[0] if isinstance(cells, torch.Tensor) else None
    out = []
    bar = tqdm(total=total, unit="cell", disable=(None if progress is None else not progress), desc=descriptor.name)
    with torch.no_grad(), bar:
        for batch in batches:
            for i in range(0, batch.shape[0], chunk_size):
                part = batch[i : i + chunk_size]
                out.append(descriptor(part))
                bar.update(part.shape[0])
    if not out:
        return torch.zeros((0, descriptor.out_dim))
    return torch.cat(out)
