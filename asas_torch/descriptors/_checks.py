"""Input checks shared by every descriptor (one helper, kornia style)."""

from __future__ import annotations

from collections.abc import Iterable

import torch

__all__ = ["DescriptorInputError", "NotFittedError", "check_cells", "check_option", "check_scales"]


class DescriptorInputError(ValueError):
    """Cells of the wrong shape, dtype or content were given to a descriptor."""


def check_option(name: str, value, allowed: Iterable) -> None:
    """Raise a ValueError naming ``name`` and the allowed values."""
    allowed = tuple(allowed)
    if value not in allowed:
        raise ValueError(f"{name}={value!r} is not allowed; expected one of {', '.join(map(repr, allowed))}")


def check_scales(scales, name: str = "scales") -> tuple[float, ...]:
    """A non-empty tuple of positive finite floats."""
    try:
        out = tuple(float(s) for s in scales)
    except TypeError:
        raise ValueError(f"{name}: expected a list of numbers, got {scales!r}") from None
    if not out or any(not (s > 0 and s < float("inf")) for s in out):
        raise ValueError(f"{name}: expected positive numbers, got {list(scales)!r}")
    return out


def check_cells(cells, min_size: int = 1, what: str = "descriptor", finite: bool = True) -> torch.Tensor:
    """Check a batch of cells and return it as a float tensor.

    Args:
        cells: tensor ``(B, 1, h, w)`` of floats (float32 in [0, 1] by convention).
        min_size: smallest allowed ``h`` and ``w`` (the largest filter support).
        what: name used in the error message.
        finite: also check that every value is finite (a pass over the
            cells; a descriptor whose output is non-finite whenever an input
            is skips it and calls :func:`check_finite` on a non-finite output).

    Returns:
        ``cells`` unchanged (float32 or float64).

    Raises:
        DescriptorInputError: naming the shape, dtype or the non-finite values.
    """
    if not isinstance(cells, torch.Tensor):
        raise DescriptorInputError(f"{what}: cells must be a torch.Tensor of shape (B, 1, h, w), got {type(cells).__name__}")
    if cells.ndim != 4 or cells.shape[1] != 1:
        raise DescriptorInputError(
            f"{what}: cells must have shape (B, 1, h, w) (one grey channel), got shape {tuple(cells.shape)}"
        )
    if not cells.is_floating_point():
        raise DescriptorInputError(f"{what}: cells must be float (float32 in [0, 1]), got dtype {cells.dtype}")
    h, w = cells.shape[-2:]
    if h < min_size or w < min_size:
        raise DescriptorInputError(
            f"{what}: cells of shape {tuple(cells.shape)} are smaller than the largest filter support "
            f"{min_size}x{min_size}; use larger cells or smaller scales"
        )
    # One cheap reduction first; the per-cell scan runs only if the sum is not
    # finite (NaN/inf, or finite values so large that the sum overflows).
    if finite and cells.numel() and not bool(torch.isfinite(cells.sum())):
        check_finite(cells, what)
    return cells


def check_finite(cells: torch.Tensor, what: str = "descriptor") -> None:
    """Raise naming the first cells that hold NaN or inf, if any.

    Raises:
        DescriptorInputError: ``"<what>: cells hold NaN or inf values (first bad cells: [...])"``.
    """
    bad = (~torch.isfinite(cells)).flatten(1).any(1).nonzero().flatten()[:5].tolist()
    if bad:
        raise DescriptorInputError(f"{what}: cells hold NaN or inf values (first bad cells: {bad})")


class NotFittedError(ValueError, AttributeError):
    """A descriptor that learns from data (Textons) was used before ``fit``."""
