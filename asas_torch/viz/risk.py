"""Risk-map overlays in the style of the thesis's mission-control GUI
(figure 5-1): the camera image with the big grid filled and outlined in the
colour of its predicted risk, each sub-cell outlined in the colour of its
terrain class, and the big cell's class and confidence at its lower left.

Drawn with PIL (no matplotlib figure per frame, so a drive's worth of
overlays is cheap). Colours come from :mod:`asas_torch.viz.colors`.

Example:
    >>> rgb = risk_overlay(result.image, result.risk)  # doctest: +SKIP
    >>> save_png("step_000.png", rgb)  # doctest: +SKIP
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from asas_torch.viz.colors import RISK_COLORS, class_color

__all__ = ["risk_overlay", "terrain_overlay", "png_bytes", "save_png", "big_cell_boxes"]


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has no sized default font
        return ImageFont.load_default()


def _base_rgb(image: np.ndarray) -> np.ndarray:
    img = np.clip(np.asarray(image, dtype=np.float32), 0.0, 1.0)
    if img.ndim != 2:
        raise ValueError(f"overlay: expected a 2-D grayscale image, got shape {img.shape}")
    g = (img * 255.0 + 0.5).astype(np.uint8)
    return np.repeat(g[..., None], 3, axis=-1)


def _cell_colors(risk) -> dict[int, tuple[int, int, int]]:
    return {i: class_color(name, i) for i, name in enumerate(risk.classes)} | {-1: class_color("unknown")}


def big_cell_boxes(risk) -> np.ndarray:
    """``(G, G, 4)`` pixel boxes (top, left, bottom, right; exclusive) of the
    big cells; empty blocks get a zero-size box."""
    if risk.origins is None or risk.cell_size is None:
        raise ValueError("overlay: the risk map carries no cell origins (it was not made from an image)")
    g = risk.big.size
    s = int(risk.cell_size)
    rb, cb = risk.big.row_bounds, risk.big.col_bounds
    boxes = np.zeros((g, g, 4), dtype=np.int64)
    for i in range(g):
        for j in range(g):
            if rb[i + 1] > rb[i] and cb[j + 1] > cb[j]:
                top, left = risk.origins[rb[i], cb[j]]
                bottom, right = risk.origins[rb[i + 1] - 1, cb[j + 1] - 1] + s
                boxes[i, j] = (top, left, bottom, right)
    return boxes


def _blend(rgb: np.ndarray, box, color, alpha: float) -> None:
    t, l, b, r = box
    if b <= t or r <= l:
        return
    patch = rgb[t:b, l:r].astype(np.float32)
    rgb[t:b, l:r] = (patch * (1 - alpha) + np.asarray(color, np.float32) * alpha + 0.5).astype(np.uint8)


def terrain_overlay(image, risk, alpha: float = 0.45) -> np.ndarray:
    """Sub-cells tinted by terrain class (unknown black): the class overlay
    of :func:`asas_torch.viz.overlay.overlay_cells`. ``(H, W, 3)`` uint8."""
    from asas_torch.viz.overlay import overlay_cells

    if risk.origins is None or risk.cell_size is None:
        raise ValueError("overlay: the risk map carries no cell origins (it was not made from an image)")
    return overlay_cells(image, risk.origins.reshape(-1, 2), risk.labels.ravel(), int(risk.cell_size),
                         risk.classes, alpha)


def risk_overlay(image, risk, fill_alpha: float = 0.28, legend: bool = True) -> np.ndarray:
    """The GUI view: big cells by risk, sub-cells by terrain, labels.

    Args:
        image: ``(H, W)`` float grayscale in [0, 1].
        risk: the :class:`~asas_torch.pipeline.risk.RiskMap` of that image.
        fill_alpha: opacity of the risk fill of each big cell.
        legend: add a legend strip under the image.

    Returns:
        ``(H [+ legend], W, 3)`` uint8 RGB.
    """
    from PIL import Image, ImageDraw

    rgb = _base_rgb(image)
    h, w = rgb.shape[:2]
    boxes = big_cell_boxes(risk)
    g = risk.big.size
    if risk.origins.size:
        top = int(risk.origins[..., 0].min())
        rgb[:top] = (rgb[:top] * 0.55).astype(np.uint8)  # the far field, not classified
    for i in range(g):
        for j in range(g):
            _blend(rgb, boxes[i, j], RISK_COLORS[str(risk.big_risk_level[i, j])], fill_alpha)
    im = Image.fromarray(rgb)
    draw = ImageDraw.Draw(im)
    colors = _cell_colors(risk)
    s = int(risk.cell_size)
    inset = max(2, s // 12)
    width_sub = max(1, s // 25)
    n_rows, n_cols = risk.grid_shape
    for r in range(n_rows):
        for c in range(n_cols):
            t, l = (int(v) for v in risk.origins[r, c])
            draw.rectangle(
                [l + inset, t + inset, l + s - 1 - inset, t + s - 1 - inset],
                outline=colors[int(risk.labels[r, c])], width=width_sub,
            )
    font_px = max(10, min(h, w) // 32)
    font = _font(font_px)
    border = max(2, s // 12)
    for i in range(g):
        for j in range(g):
            t, l, b, rr = (int(v) for v in boxes[i, j])
            if b <= t:
                continue
            draw.rectangle([l, t, rr - 1, b - 1], outline=RISK_COLORS[str(risk.big_risk_level[i, j])], width=border)
            lab = int(risk.big.labels[i, j])
            text = f"{risk.name_of(lab)} {100 * risk.big.confidence[i, j]:.0f}%"
            x, y = l + border + 2, b - border - font_px - 4
            tb = draw.textbbox((x, y), text, font=font)
            draw.rectangle([tb[0] - 2, tb[1] - 1, tb[2] + 2, tb[3] + 1], fill=(0, 0, 0))
            draw.text((x, y), text, fill=(255, 255, 255), font=font)
    out = np.asarray(im)
    if legend:
        out = np.concatenate([out, _legend(w, risk, font_px)], axis=0)
    return out


def _legend(width: int, risk, font_px: int) -> np.ndarray:
    from PIL import Image, ImageDraw

    height = font_px * 2 + 12
    im = Image.new("RGB", (width, height), (20, 20, 20))
    draw = ImageDraw.Draw(im)
    font = _font(font_px)
    items = [(f"risk {k}", RISK_COLORS[k]) for k in ("low", "medium", "high", "no data")]
    items2 = [(name, class_color(name, i)) for i, name in enumerate(risk.classes)] + [("unknown", class_color("unknown"))]
    for row, entries in enumerate((items, items2)):
        x, y = 6, 4 + row * (font_px + 4)
        for text, color in entries:
            draw.rectangle([x, y + 1, x + font_px, y + font_px], fill=color, outline=(200, 200, 200))
            x += font_px + 4
            draw.text((x, y), text, fill=(235, 235, 235), font=font)
            x = draw.textbbox((x, y), text, font=font)[2] + 12
    return np.asarray(im)


def png_bytes(rgb: np.ndarray) -> bytes:
    """Encode an ``(H, W, 3)`` uint8 array as PNG bytes."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(rgb, dtype=np.uint8)).save(buf, format="PNG", optimize=False)
    return buf.getvalue()


def save_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an ``(H, W, 3)`` uint8 array as a PNG file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(png_bytes(rgb))
    return path
