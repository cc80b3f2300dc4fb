"""Class overlays: each classified cell tinted with its class colour
(sand red/orange, bedrock blue, gravel green, unknown black; viz/colors.py).
Pixels outside every cell (the discarded far field, partial edge cells) stay
as the grey image."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from .colors import class_color

__all__ = ["overlay_cells", "encode_png_rgb", "encode_png_indexed", "save_overlay_png", "palette", "tint_table",
           "indexed_palette"]


def palette(classes: Sequence[str]) -> np.ndarray:
    """``(C + 1, 3)`` uint8 colours: one per class, then "unknown" (black)."""
    cols = [class_color(c, i) for i, c in enumerate(classes)] + [class_color("unknown")]
    return np.asarray(cols, dtype=np.uint8)


def tint_table(pal: np.ndarray, alpha: float = 0.45) -> np.ndarray:
    """Every tinted pixel value, precomputed: ``(C + 2, 256, 3)`` uint8 where
    row ``k < C`` is grey level ``g`` tinted with class ``k``'s colour,
    ``rint(g (1 - alpha) + colour alpha)``; row ``C`` is "unknown", painted
    with its colour outright; row ``C + 1`` is "no cell", the grey kept.

    ``pal`` is :func:`palette`'s ``(C + 1, 3)``. A tinted overlay is then one
    lookup per pixel, ``table[label, grey]``, three times faster than
    blending in floats and the same bytes."""
    pal = np.asarray(pal, dtype=np.float64)
    n_cls = pal.shape[0] - 1
    weight = np.full((n_cls + 2, 1, 1), alpha, dtype=np.float64)
    weight[n_cls], weight[n_cls + 1] = 1.0, 0.0
    colour = np.concatenate([pal, np.zeros((1, 3))])[:, None, :]
    grey = np.arange(256, dtype=np.float64)[None, :, None]
    return np.clip(np.rint(grey * (1 - weight) + colour * weight), 0, 255).astype(np.uint8)


def indexed_palette(classes: Sequence[str], alpha: float = 0.45) -> tuple[int, np.ndarray]:
    """A 256-colour palette for indexed overlays: ``(levels, (256, 3) uint8)``.

    Entry ``k * levels + q`` is grey level ``round(q * 255 / (levels - 1))``
    tinted with class ``k``'s colour (:func:`tint_table`); entry
    ``C * levels`` is "unknown", ``C * levels + 1`` "no cell" (black).
    ``levels = 254 // C`` grey levels per class (84 for three classes: the
    tint keeps 55% of the grey range, so a step is under 2 output levels).
    An indexed PNG is a third of the bytes of an RGB one and encodes three
    times faster (docs/archive.md)."""
    n_cls = len(classes)
    levels = min(256, 254 // max(n_cls, 1))
    if levels < 2:
        raise ValueError(f"indexed_palette: {n_cls} classes leave fewer than 2 grey levels each")
    table = tint_table(palette(classes), alpha)
    grey = np.rint(np.arange(levels) * (255.0 / (levels - 1))).astype(np.intp)
    pal = np.zeros((256, 3), dtype=np.uint8)
    pal[: n_cls * levels] = table[:n_cls, grey].reshape(-1, 3)
    pal[n_cls * levels] = table[n_cls, 0]  # unknown: its colour outright
    pal[n_cls * levels + 1] = 0  # no cell
    return levels, pal


def overlay_cells(
    image: np.ndarray,
    origins: np.ndarray,
    labels: np.ndarray,
    cell_size: int,
    classes: Sequence[str],
    alpha: float = 0.45,
) -> np.ndarray:
    """Tint each cell of a grey image with its class colour.

    Args:
        image: ``(H, W)`` float in [0, 1] (or uint8).
        origins: ``(n, 2)`` (row, col) of each cell's top-left pixel.
        labels: ``(n,)`` class indices; ``-1`` (or ``len(classes)``) is unknown.
        cell_size: cell side in pixels.
        classes: class names (colours by name).
        alpha: colour weight; unknown cells are painted black outright.

    Returns:
        ``(H, W, 3)`` uint8 RGB.

    Example:
        >>> img = np.full((4, 4), 0.5, np.float32)
        >>> out = overlay_cells(img, np.array([[0, 0]]), np.array([1]), 2, ["sand", "bedrock"], alpha=1.0)
        >>> out[0, 0].tolist(), out[3, 3].tolist()
        ([40, 90, 230], [128, 128, 128])
    """
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"image: expected a (H, W) grey image, got shape {img.shape}")
    grey = img if img.dtype == np.uint8 else np.clip(np.rint(img.astype(np.float32) * 255.0), 0, 255).astype(np.uint8)
    h, w = grey.shape
    origins = np.asarray(origins, dtype=np.int64).reshape(-1, 2)
    labels = np.asarray(labels, dtype=np.int64).reshape(-1)
    if origins.shape[0] != labels.shape[0]:
        raise ValueError(f"labels: {labels.shape[0]} labels for {origins.shape[0]} cells")
    n_cls = len(classes)
    lab = np.where((labels < 0) | (labels >= n_cls), n_cls, labels)
    # Per-pixel label map at cell resolution ("no cell" outside), then one
    # table lookup per pixel.
    label_map = np.full((h, w), n_cls + 1, dtype=np.intp)
    for (r, c), l in zip(origins, lab):
        label_map[r : r + cell_size, c : c + cell_size] = l
    table = tint_table(palette(classes), alpha).reshape(-1, 3)
    out = np.take(table, label_map * 256 + grey, axis=0)
    return out


def encode_png_rgb(rgb: np.ndarray, compress_level: int = 1) -> bytes:
    """An 8-bit RGB (or grey) image as PNG bytes: filter type 0 ("None") on
    every row and one zlib stream.

    PNG (ISO/IEC 15948) is a signature, an ``IHDR`` chunk, ``IDAT`` chunks
    holding the zlib-compressed rows (each row prefixed by its filter type)
    and ``IEND``; each chunk is length, type, data, CRC-32. Pillow's encoder
    tries a filter per row first, which on our tinted overlays doubled the
    encoding time (4.1 ms against 2.1 ms per 250x150 overlay, zlib level 1)
    and gave a larger file (51 kB against 48 kB). ``zlib.compress`` releases
    the GIL, so a writer thread encodes while the main thread classifies.
    """
    import struct
    import zlib

    a = np.ascontiguousarray(rgb)
    if a.dtype != np.uint8 or a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3):
        raise ValueError(f"encode_png_rgb: expected uint8 (h, w) or (h, w, 3), got {a.dtype} {a.shape}")
    h, w = a.shape[:2]
    rows = np.empty((h, 1 + a[0].size), dtype=np.uint8)
    rows[:, 0] = 0  # filter type 0 on every row
    rows[:, 1:] = a.reshape(h, -1)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    colour_type = 2 if a.ndim == 3 else 0
    header = struct.pack(">IIBBBBB", w, h, 8, colour_type, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
            + chunk(b"IDAT", zlib.compress(rows.tobytes(), compress_level)) + chunk(b"IEND", b""))


def encode_png_indexed(index: np.ndarray, colours: np.ndarray, compress_level: int = 1) -> bytes:
    """An 8-bit palette image as PNG bytes (colour type 3, a ``PLTE`` chunk of
    ``colours``), filter type 0 on every row, as :func:`encode_png_rgb`."""
    import struct
    import zlib

    a = np.ascontiguousarray(index)
    pal = np.ascontiguousarray(colours, dtype=np.uint8)
    if a.dtype != np.uint8 or a.ndim != 2:
        raise ValueError(f"encode_png_indexed: expected uint8 (h, w) indices, got {a.dtype} {a.shape}")
    if pal.ndim != 2 or pal.shape[1] != 3 or not 1 <= pal.shape[0] <= 256:
        raise ValueError(f"encode_png_indexed: expected (n <= 256, 3) colours, got {pal.shape}")
    h, w = a.shape
    rows = np.empty((h, 1 + w), dtype=np.uint8)
    rows[:, 0] = 0
    rows[:, 1:] = a

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", w, h, 8, 3, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"PLTE", pal.tobytes())
            + chunk(b"IDAT", zlib.compress(rows.tobytes(), compress_level)) + chunk(b"IEND", b""))


def save_overlay_png(path: str | Path, image: np.ndarray, compress_level: int = 1,
                     colours: np.ndarray | None = None) -> Path:
    """Write an overlay, atomically (temporary file, then rename): RGB
    (:func:`encode_png_rgb`), or palette indices with their ``colours``
    (:func:`encode_png_indexed`); fast zlib level by default (archives are
    large)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    data = encode_png_rgb(image, compress_level) if colours is None else encode_png_indexed(image, colours,
                                                                                            compress_level)
    tmp.write_bytes(data)
    tmp.replace(path)
    return path
