"""Rotational invariance for orientation histograms (thesis 3.2.1 IV, 3.2.2 IV).

A descriptor of ``S`` scales by ``n`` orientations is made rotation invariant
by circularly rolling each scale's ``n`` bins:

- ``"none"``: left as it is.
- ``"local"``: per scale, so that that scale's largest bin comes first.
- ``"global"``: every scale by the same shift, the argmax of the bins summed
  over scales (relative orientation between scales is kept).

Ties pick the first maximal bin (as ``numpy.argmax``), so a constant histogram
is left unrolled.

Mirror symmetry (:func:`mirror_symmetric`): mirroring a cell maps an edge at
``theta`` to ``-theta`` (mod 180), so with centralised bins bin ``j`` goes to
bin ``-j mod n``; after a local or global roll (whose reference bin goes to
0) the same holds. Averaging each scale's bins with their reflection is
therefore the mean of the descriptors of the cell and of its mirror image,
computed from one histogram (checked against the mirrored cells in
``tests/test_descriptors_hog.py``). With the 90-degree rotations that RI
absorbs, it is the mean over all 8 symmetries of the square.
"""

from __future__ import annotations

import torch

from ._checks import check_option

__all__ = ["RI_MODES", "rotate_invariant", "mirror_symmetric"]

RI_MODES = ("none", "local", "global")


def rotate_invariant(hist: torch.Tensor, ri: str = "local") -> torch.Tensor:
    """Roll orientation bins so the descriptor ignores rotation.

    Args:
        hist: ``(B, S, n)`` histograms (``S`` scales, ``n`` orientations).
        ri: "none", "local" or "global".

    Returns:
        ``(B, S, n)``, each scale's bins rolled left by its reference bin.

    Example:
        >>> h = torch.tensor([[[0., 3., 1., 0.], [2., 0., 0., 5.]]])
        >>> rotate_invariant(h, "local").tolist()
        [[[3.0, 1.0, 0.0, 0.0], [5.0, 2.0, 0.0, 0.0]]]
    """
    check_option("ri", ri, RI_MODES)
    if ri == "none":
        return hist
    n = hist.shape[-1]
    if ri == "local":
        shift = hist.argmax(dim=-1, keepdim=True)  # (B, S, 1)
    else:
        shift = hist.sum(dim=1).argmax(dim=-1)[:, None, None].expand(-1, hist.shape[1], 1)
    idx = (shift + torch.arange(n, device=hist.device)) % n
    return torch.gather(hist, -1, idx)


def mirror_symmetric(hist: torch.Tensor) -> torch.Tensor:
    """Each scale's bins averaged with their reflection (bin ``j`` with ``-j mod n``).

    Args:
        hist: ``(B, S, n)`` histograms with centralised bins, rolled or not.

    Returns:
        ``(B, S, n)``, invariant to mirroring the cell (see the module text).

    Example:
        >>> mirror_symmetric(torch.tensor([[[4., 2., 0., 0.]]])).tolist()
        [[[4.0, 1.0, 0.0, 1.0]]]
    """
    n = hist.shape[-1]
    reflected = (-torch.arange(n, device=hist.device)) % n
    return (hist + hist[..., reflected]) * 0.5
