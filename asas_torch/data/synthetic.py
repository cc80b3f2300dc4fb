"""The embedded default data: a procedural generator of **synthetic** Mars-like
terrain scenes with per-pixel labels.

Nothing here is real rover imagery. The generator exists so that a fresh
machine can run every part of the system (``asas demo``, the tests) with no
downloads. It is built so that the cues the ASAS descriptors use carry class
information the way they do in real images:

- **sand** (label 0): smooth, mid-bright ground with ripples (an oriented
  sinusoid whose phase is warped by a smooth random field) and faint grain
  noise: weak gradients with one dominant orientation;
- **bedrock** (label 1): bright, flat slabs (a warped Voronoi tessellation),
  each slab with its own albedo, separated by thin dark cracks: the brightest
  class, smooth inside a slab;
- **gravel** (label 2): many small pebbles (random ellipses, lit from one side
  with a shadow on the other) on a darker soil: strong gradients in all
  orientations, darker on average.

Regions are large irregular patches (the argmax of three smoothed random
fields), so most 50x50 cells are pure. Everything is drawn from one
``numpy.random.Generator`` seeded with ``seed``: the same seed gives the same
scene, bit for bit.

Example:
    >>> from asas_torch.data.synthetic import generate_scene
    >>> image, mask = generate_scene(seed=0, height=200, width=200)
    >>> image.shape, image.dtype.name, sorted(set(mask.ravel().tolist())) <= [0, 1, 2]
    ((200, 200), 'float32', True)
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

__all__ = [
    "CLASSES",
    "TextureParams",
    "generate_scene",
    "generate_split_scene",
    "render_class",
    "scene_seed",
    "make_synthetic_archive",
    "make_synthetic_cells",
    "save_image_png",
]

#: Class names of the generator, in mask-value order.
CLASSES = ("sand", "bedrock", "gravel")
LAYOUTS = ("patches", "halves")


@dataclass(frozen=True)
class TextureParams:
    """Appearance parameters of the synthetic terrain (documented in docs/data.md)."""

    # sand
    sand_level: float = 0.50
    sand_ripple_amplitude: float = 0.05
    sand_wavelength: tuple[float, float] = (7.0, 14.0)
    sand_grain_noise: float = 0.012
    # bedrock
    bedrock_level: float = 0.66
    bedrock_albedo_spread: float = 0.06
    bedrock_slab_size: float = 90.0
    bedrock_crack_width: float = 1.3
    bedrock_crack_depth: float = 0.55
    bedrock_grain_noise: float = 0.010
    # gravel
    gravel_soil_level: float = 0.36
    gravel_pebble_level: tuple[float, float] = (0.40, 0.62)
    gravel_pebble_radius: tuple[float, float] = (1.5, 5.0)
    gravel_density: float = 1.0 / 55.0
    gravel_shadow: float = 0.5
    gravel_grain_noise: float = 0.02
    # whole scene
    patch_scale: float = 110.0
    illumination_range: tuple[float, float] = (0.92, 1.08)
    sensor_noise: float = 0.004


DEFAULT_PARAMS = TextureParams()


def scene_seed(seed: int, stream: int, index: int) -> int:
    """A scene's own seed from a base ``seed``, a ``stream`` tag (0: archive,
    1: cell folders) and its ``index``, so archives and cell folders made
    from the same base seed never share a scene."""
    if seed < 0:
        raise ValueError(f"seed must be non-negative, got {seed}")
    return int(np.random.SeedSequence([int(seed), int(stream), int(index)]).generate_state(1, np.uint64)[0])


def _smooth_field(rng: np.random.Generator, height: int, width: int, scale: float) -> np.ndarray:
    """A zero-mean, unit-variance random field with correlation length about
    ``scale`` pixels (white noise on a coarse grid, smoothed, upsampled
    bicubically)."""
    from scipy import ndimage  # here, not at the top: it costs 0.3 s to import, and
    # importing asas_torch.data (every `asas classify`) should not pay that.

    gh = max(4, int(math.ceil(height / scale)) + 1)
    gw = max(4, int(math.ceil(width / scale)) + 1)
    coarse = ndimage.gaussian_filter(rng.standard_normal((gh, gw)), 0.7, mode="wrap")
    t = torch.from_numpy(coarse.astype(np.float32))[None, None]
    field = F.interpolate(t, size=(height, width), mode="bicubic", align_corners=True)[0, 0].numpy()
    field = field.astype(np.float64)
    field = field - field.mean()
    std = field.std()
    return field / std if std > 0 else field


def _grain(rng: np.random.Generator, height: int, width: int, sigma: float = 0.7) -> np.ndarray:
    from scipy import ndimage

    g = ndimage.gaussian_filter(rng.standard_normal((height, width)), sigma)
    return g / (g.std() + 1e-12)


def _sand(rng, h, w, p: TextureParams) -> np.ndarray:
    theta = rng.uniform(0.0, math.pi)
    lam = rng.uniform(*p.sand_wavelength)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    warp = 2.5 * _smooth_field(rng, h, w, 80.0)
    phase = 2.0 * math.pi * (xx * math.cos(theta) + yy * math.sin(theta)) / lam + warp
    s = np.sin(phase)
    # Ripples are asymmetric (gentle stoss side, steep lee side): skew the wave.
    ripples = s + 0.35 * np.sin(2 * phase + 0.8)
    ripples /= np.abs(ripples).max() + 1e-12
    low = 0.03 * _smooth_field(rng, h, w, 120.0)
    return p.sand_level + p.sand_ripple_amplitude * ripples + low + p.sand_grain_noise * _grain(rng, h, w)


def _bedrock(rng, h, w, p: TextureParams) -> np.ndarray:
    n_seeds = max(4, int(round(h * w / p.bedrock_slab_size**2 * 1.5)))
    seeds = np.column_stack([rng.uniform(-20, h + 20, n_seeds), rng.uniform(-20, w + 20, n_seeds)])
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    # Warping the coordinates bends the slab edges into irregular cracks.
    wy = yy + 6.0 * _smooth_field(rng, h, w, 40.0)
    wx = xx + 6.0 * _smooth_field(rng, h, w, 40.0)
    wy, wx = wy.astype(np.float32), wx.astype(np.float32)
    d1 = np.full((h, w), np.inf, dtype=np.float32)
    d2 = np.full((h, w), np.inf, dtype=np.float32)
    slab = np.zeros((h, w), dtype=np.int64)
    for k, (sy, sx) in enumerate(seeds.astype(np.float32)):
        d = (wy - sy) ** 2
        d += (wx - sx) ** 2
        closer = d < d1
        np.minimum(d2, d, out=d2)
        d2[closer] = d1[closer]
        d1[closer] = d[closer]
        slab[closer] = k
    gap = (np.sqrt(d2) - np.sqrt(d1)).astype(np.float64)
    albedo = p.bedrock_level + p.bedrock_albedo_spread * rng.standard_normal(n_seeds)
    width_px = p.bedrock_crack_width * rng.uniform(0.8, 1.3, n_seeds)[slab]
    crack = np.exp(-((gap / width_px) ** 2))
    base = albedo[slab] + 0.025 * _smooth_field(rng, h, w, 60.0)
    img = base * (1.0 - p.bedrock_crack_depth * crack)
    return img + p.bedrock_grain_noise * _grain(rng, h, w)


def _gravel(rng, h, w, p: TextureParams, where: np.ndarray | None = None) -> np.ndarray:
    img = p.gravel_soil_level + 0.02 * _smooth_field(rng, h, w, 80.0) + p.gravel_grain_noise * _grain(rng, h, w, 0.6)
    light = rng.uniform(0.0, 2.0 * math.pi)
    ly, lx = math.sin(light), math.cos(light)
    n = int(round(h * w * p.gravel_density))
    cy = rng.uniform(0, h, n)
    cx = rng.uniform(0, w, n)
    a = rng.uniform(*p.gravel_pebble_radius, n)
    b = a * rng.uniform(0.55, 1.0, n)
    ang = rng.uniform(0.0, math.pi, n)
    level = rng.uniform(*p.gravel_pebble_level, n)
    if where is not None:
        # Only pebbles near the gravel region are drawn (the rest would be masked away).
        from scipy import ndimage

        grown = ndimage.binary_dilation(where, iterations=6)
        keep = grown[np.clip(cy.astype(int), 0, h - 1), np.clip(cx.astype(int), 0, w - 1)]
        cy, cx, a, b, ang, level = cy[keep], cx[keep], a[keep], b[keep], ang[keep], level[keep]
    if len(cy) == 0:
        return img
    # All pebbles at once on a fixed window around each centre; shadows are
    # painted first, then pebbles in order (a later pebble covers an earlier one).
    r = int(math.ceil(p.gravel_pebble_radius[1])) + 3
    off = np.arange(-r, r + 1, dtype=np.float64)
    py = np.floor(cy)[:, None, None] + off[None, :, None]
    px = np.floor(cx)[:, None, None] + off[None, None, :]
    dy = py - cy[:, None, None]
    dx = px - cx[:, None, None]
    c = np.cos(ang)[:, None, None]
    s = np.sin(ang)[:, None, None]
    a3, b3 = a[:, None, None], b[:, None, None]
    inb = (py >= 0) & (py < h) & (px >= 0) & (px < w)
    flat = (np.clip(py, 0, h - 1) * w + np.clip(px, 0, w - 1)).astype(np.int64)
    sy, sx = dy + 0.6 * a3 * ly, dx + 0.6 * a3 * lx
    shadow = ((sx * c + sy * s) / a3) ** 2 + ((-sx * s + sy * c) / b3) ** 2 <= 1.0
    covered = np.zeros(h * w, dtype=bool)
    covered[flat[shadow & inb]] = True
    img = img.ravel()
    img[covered] *= p.gravel_shadow
    inside = (((dx * c + dy * s) / a3) ** 2 + ((-dx * s + dy * c) / b3) ** 2 <= 1.0) & inb
    # Lambert-like shading: the side facing the light is brighter.
    shade = level[:, None, None] * (1.0 - 0.35 * (dx * lx + dy * ly) / a3)
    img[flat[inside]] = shade[inside]
    img = img.reshape(h, w)
    return img


def render_class(name: str, rng: np.random.Generator, height: int, width: int, params: TextureParams = DEFAULT_PARAMS,
                 where: np.ndarray | None = None) -> np.ndarray:
    """One full-frame texture of class ``name`` (float64, not clipped)."""
    if name == "sand":
        return _sand(rng, height, width, params)
    if name == "bedrock":
        return _bedrock(rng, height, width, params)
    if name == "gravel":
        return _gravel(rng, height, width, params, where)
    raise ValueError(f"unknown synthetic class {name!r}; allowed: {', '.join(CLASSES)}")


def _patch_mask(rng, h, w, p: TextureParams) -> np.ndarray:
    # Fields at half resolution (boundaries need no finer detail; 4x cheaper).
    hh, hw = (h + 1) // 2, (w + 1) // 2
    fields = np.stack([_smooth_field(rng, hh, hw, p.patch_scale / 2) for _ in CLASSES])
    # A little fine-scale noise makes the boundaries ragged, as real ones are.
    fields += 0.1 * np.stack([_smooth_field(rng, hh, hw, 6.0) for _ in CLASSES])
    labels = np.argmax(fields, axis=0).astype(np.uint8)
    return np.repeat(np.repeat(labels, 2, axis=0), 2, axis=1)[:h, :w]


def _compose(rng, mask: np.ndarray, p: TextureParams) -> np.ndarray:
    h, w = mask.shape
    img = np.zeros((h, w), dtype=np.float64)
    for k, name in enumerate(CLASSES):
        where = mask == k
        if where.any():
            tex = render_class(name, rng, h, w, p, where)
            img[where] = tex[where]
    img *= rng.uniform(*p.illumination_range)
    img += p.sensor_noise * rng.standard_normal((h, w))
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def _check_size(height: int, width: int) -> None:
    if height < 8 or width < 8:
        raise ValueError(f"synthetic scene must be at least 8x8 pixels, got {height}x{width}")


def generate_scene(
    seed: int,
    height: int = 500,
    width: int = 500,
    layout: str = "patches",
    params: TextureParams = DEFAULT_PARAMS,
) -> tuple[np.ndarray, np.ndarray]:
    """A synthetic Mars-like scene and its label mask.

    Args:
        seed: any non-negative integer; the scene is a pure function of it.
        height, width: size in pixels.
        layout: ``"patches"`` (irregular regions of all three classes) or
            ``"halves"`` (left half sand, right half gravel; see
            :func:`generate_split_scene` for other pairs).
        params: appearance parameters.

    Returns:
        ``(image, mask)``: image ``(H, W)`` float32 in ``[0, 1]``, mask
        ``(H, W)`` uint8 with 0 sand, 1 bedrock, 2 gravel.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout {layout!r} is not allowed; expected one of {', '.join(LAYOUTS)}")
    if layout == "halves":
        return generate_split_scene("sand", "gravel", seed=seed, height=height, width=width, params=params)
    _check_size(height, width)
    rng = np.random.default_rng(seed)
    mask = _patch_mask(rng, height, width, params)
    return _compose(rng, mask, params), mask


def generate_split_scene(
    left: str = "sand",
    right: str = "gravel",
    seed: int = 0,
    height: int = 500,
    width: int = 500,
    params: TextureParams = DEFAULT_PARAMS,
) -> tuple[np.ndarray, np.ndarray]:
    """A scene whose left half (columns ``< width // 2``) is class ``left`` and
    right half class ``right``. Same return as :func:`generate_scene`."""
    for side, name in (("left", left), ("right", right)):
        if name not in CLASSES:
            raise ValueError(f"{side}={name!r} is not a synthetic class; allowed: {', '.join(CLASSES)}")
    _check_size(height, width)
    rng = np.random.default_rng(seed)
    mask = np.empty((height, width), dtype=np.uint8)
    mask[:, : width // 2] = CLASSES.index(left)
    mask[:, width // 2 :] = CLASSES.index(right)
    return _compose(rng, mask, params), mask


def save_image_png(path: str | Path, image: np.ndarray) -> None:
    """Write a float image in ``[0, 1]`` as an 8-bit grey PNG."""
    from PIL import Image

    Image.fromarray(np.round(np.clip(image, 0, 1) * 255).astype(np.uint8), mode="L").save(path)


def _save_mask_png(path: Path, mask: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(mask.astype(np.uint8), mode="L").save(path)


def make_synthetic_archive(
    out_dir: str | Path,
    n_images: int,
    seed: int = 0,
    size: tuple[int, int] = (500, 500),
) -> list[tuple[Path, Path]]:
    """Write ``n_images`` synthetic scenes as ``<name>_image.png`` and
    ``<name>_mask.png`` (8-bit grey, mask values 0/1/2) under ``out_dir``.

    Scene ``i`` uses :func:`scene_seed` ``(seed, 0, i)``.

    Returns:
        ``[(image_path, mask_path), ...]`` in order.
    """
    if n_images < 0:
        raise ValueError(f"n_images must be >= 0, got {n_images}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    h, w = size
    pairs = []
    for i in range(n_images):
        image, mask = generate_scene(scene_seed(seed, 0, i), h, w)
        name = f"synth_s{seed}_{i:03d}"
        ip, mp = out / f"{name}_image.png", out / f"{name}_mask.png"
        save_image_png(ip, image)
        _save_mask_png(mp, mask)
        pairs.append((ip, mp))
    return pairs


def make_synthetic_cells(
    out_dir: str | Path,
    n_per_class: int = 40,
    seed: int = 0,
    cell_size: int = 50,
    classes: Sequence[str] = CLASSES,
    scene_size: tuple[int, int] = (500, 500),
    max_scenes: int = 500,
) -> Path:
    """Write a labelled-cell folder ``<out>/<class>/<name>.png`` plus
    ``<out>/manifest.csv`` by cutting pure cells from synthetic scenes.

    Each scene gives at most ``ceil(n_per_class / 6)`` cells of a class, so
    every class spreads over at least six scenes (real groups for
    per-scene normalisation and grouped splits). Scene ``k`` uses
    :func:`scene_seed` ``(seed, 1, k)``, never the archive's seeds.

    Args:
        out_dir: output folder (created).
        n_per_class: cells of each class.
        seed: base seed.
        cell_size: side of the cells.
        classes: which synthetic classes to write (a subset of
            :data:`CLASSES`), each as its own folder.
        scene_size: ``(height, width)`` of the scenes cells are cut from.
        max_scenes: give up (ValueError) after this many scenes.

    Returns:
        ``out_dir`` as a Path. manifest.csv columns: file (relative to
        ``out_dir``), label, scene, x, y, size, purity.
    """
    classes = list(classes)
    for c in classes:
        if c not in CLASSES:
            raise ValueError(f"class {c!r} is not a synthetic class; allowed: {', '.join(CLASSES)}")
    if n_per_class <= 0:
        raise ValueError(f"n_per_class must be positive, got {n_per_class}")
    h, w = scene_size
    if cell_size > min(h, w):
        raise ValueError(f"cell size {cell_size} is larger than the synthetic scenes ({h}x{w})")
    out = Path(out_dir)
    for c in classes:
        (out / c).mkdir(parents=True, exist_ok=True)
    cap = max(1, math.ceil(n_per_class / 6))
    have = {c: 0 for c in classes}
    rows = []
    nr, nc = h // cell_size, w // cell_size
    for k in range(max_scenes):
        if all(have[c] >= n_per_class for c in classes):
            break
        sseed = scene_seed(seed, 1, k)
        image, mask = generate_scene(sseed, h, w)
        mcells = mask[: nr * cell_size, : nc * cell_size].reshape(nr, cell_size, nc, cell_size)
        lo = mcells.min(axis=(1, 3))
        hi = mcells.max(axis=(1, 3))
        pick_rng = np.random.default_rng(sseed ^ 0x5EED)
        scene = f"synth_s{seed}_c{k:03d}"
        for c in classes:
            lab = CLASSES.index(c)
            rr, cc = np.nonzero((lo == lab) & (hi == lab))
            need = min(cap, n_per_class - have[c], len(rr))
            if need <= 0:
                continue
            for j in pick_rng.choice(len(rr), size=need, replace=False):
                y, x = int(rr[j]) * cell_size, int(cc[j]) * cell_size
                name = f"{scene}_x{x:04d}_y{y:04d}_s{cell_size}.png"
                save_image_png(out / c / name, image[y : y + cell_size, x : x + cell_size])
                rows.append({"file": f"{c}/{name}", "label": c, "scene": scene, "x": x, "y": y,
                             "size": cell_size, "purity": "1.0000"})
            have[c] += need
    else:
        if not all(have[c] >= n_per_class for c in classes):
            raise ValueError(f"could not cut {n_per_class} pure cells per class from {max_scenes} scenes: {have}")
    with open(out / "manifest.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=["file", "label", "scene", "x", "y", "size", "purity"])
        writer.writeheader()
        writer.writerows(rows)
    return out
