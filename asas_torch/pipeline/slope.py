"""Terrain slope per grid cell: from a per-pixel slope map, a single given
slope, a height map, or a stereo depth map.

Slope is in degrees, the angle between the terrain surface and the horizontal
(the *tilt* of the surface). The trafficability model is trained on the
rover's pitch, which on a plane never exceeds the plane's tilt, so using the
tilt for terrain ahead is the conservative choice (docs/pipeline.md).

Camera model for depth maps (:func:`depth_to_points`): an ideal pinhole with
square pixels, focal length ``focal_px`` in pixels, principal point at the
image centre unless given, no roll, optical axis pitched ``tilt_deg`` below
the horizon. The depth is the *z-depth* along the optical axis (what stereo
disparity gives, ``Z = f B / d``), in any length unit; slope does not depend
on the unit. Pixels with a non-finite or non-positive depth are ignored.

Height maps (:func:`slope_from_height`) are orthographic digital elevation
models on a square grid with ground sample distance ``gsd`` (same unit as
the heights), aligned pixel for pixel with the image.

Example:
    >>> import numpy as np
    >>> origins = np.array([[0, 0], [0, 50]])
    >>> cell_slopes(np.full((50, 100), 7.0), origins, 50).tolist()
    [7.0, 7.0]
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch

__all__ = [
    "SlopeInputError",
    "SLOPE_REDUCTIONS",
    "cell_slopes",
    "reduce_slopes",
    "slope_from_height",
    "depth_to_points",
    "slope_from_depth",
    "resolve_cell_slopes",
]

#: How many per-pixel slopes become one per cell.
SLOPE_REDUCTIONS = ("mean", "max")


class SlopeInputError(ValueError):
    """A slope, slope map, height map or depth map does not fit the image."""


def _check_reduce(reduce: str) -> None:
    if reduce not in SLOPE_REDUCTIONS:
        raise ValueError(f"slope reduce={reduce!r} is not allowed; expected one of {', '.join(SLOPE_REDUCTIONS)}")


def _check_map(name: str, array, image_shape: tuple[int, int] | None) -> np.ndarray:
    array = np.asarray(array, dtype=np.float64)
    if array.ndim != 2:
        raise SlopeInputError(f"{name}: expected a 2-D (H, W) array, got shape {array.shape}")
    if image_shape is not None and tuple(array.shape) != tuple(image_shape):
        raise SlopeInputError(
            f"{name}: shape {tuple(array.shape)} does not match the image's {tuple(image_shape)}; "
            "the map must be registered pixel for pixel with the image"
        )
    return array


def _cell_windows(array: np.ndarray, origins: np.ndarray, cell_size: int, name: str) -> np.ndarray:
    """The ``(B, s, s)`` windows of ``array`` under each cell."""
    origins = np.asarray(origins, dtype=np.int64).reshape(-1, 2)
    h, w = array.shape
    if len(origins) and (
        origins.min() < 0 or (origins[:, 0] + cell_size).max() > h or (origins[:, 1] + cell_size).max() > w
    ):
        raise SlopeInputError(f"{name}: cells of size {cell_size} at the given origins fall outside its {h}x{w} area")
    offs = np.arange(cell_size)
    rows = origins[:, 0, None, None] + offs[None, :, None]
    cols = origins[:, 1, None, None] + offs[None, None, :]
    return array[rows, cols]


def reduce_slopes(values: np.ndarray, reduce: str = "mean", axis=-1) -> np.ndarray:
    """Mean or max over ``axis``, ignoring NaN (all-NaN gives NaN, silently)."""
    _check_reduce(reduce)
    values = np.asarray(values, dtype=np.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN slices -> NaN is the intended answer
        return np.nanmean(values, axis=axis) if reduce == "mean" else np.nanmax(values, axis=axis)


def cell_slopes(slope_map, origins, cell_size: int, reduce: str = "mean", image_shape=None) -> np.ndarray:
    """One slope per cell from a per-pixel slope map (degrees).

    Args:
        slope_map: ``(H, W)`` slopes in degrees; NaN marks "no slope here".
        origins: ``(B, 2)`` (row, col) of each cell's top-left pixel.
        cell_size: side of the square cells in pixels.
        reduce: "mean" (default) or "max" (steepest pixel) over each cell.
        image_shape: if given, the map must have exactly this shape.

    Returns:
        ``(B,)`` float64 slopes; NaN where a cell has no finite slope.
    """
    _check_reduce(reduce)
    slope_map = _check_map("slope map", slope_map, image_shape)
    slope_map = np.where(np.isfinite(slope_map), slope_map, np.nan)
    windows = _cell_windows(slope_map, origins, cell_size, "slope map")
    return reduce_slopes(windows.reshape(len(windows), -1), reduce)


def slope_from_height(height, gsd: float, image_shape=None) -> np.ndarray:
    """Per-pixel slope (degrees) of an orthographic height map.

    ``atan(|grad z|)`` with central differences (one-sided at the border),
    spacing ``gsd`` in the heights' unit.

    Args:
        height: ``(H, W)`` heights; NaN where unknown.
        gsd: ground sample distance (pixel spacing), > 0.

    Returns:
        ``(H, W)`` float64 slopes in degrees.
    """
    if not (isinstance(gsd, (int, float)) and gsd > 0 and math.isfinite(gsd)):
        raise SlopeInputError(f"height map: ground sample distance gsd={gsd!r} must be a positive number")
    height = _check_map("height map", height, image_shape)
    if min(height.shape) < 2:
        raise SlopeInputError(f"height map: needs at least 2x2 pixels, got {height.shape}")
    gy, gx = np.gradient(height, float(gsd))
    return np.degrees(np.arctan(np.hypot(gx, gy)))


def depth_to_points(
    depth, focal_px: float, tilt_deg: float, principal_point: tuple[float, float] | None = None
) -> np.ndarray:
    """Back-project a z-depth map to 3-D points in a gravity-aligned frame.

    The frame has x to the right, y forward (horizontal) and z up; the camera
    is at the origin. Pixel ``(v, u)`` (row, col) at depth ``Z`` is the camera
    point ``((u - cx) Z / f, (v - cy) Z / f, Z)`` (x right, y down, z along the
    optical axis), rotated by the tilt about the x axis.

    Args:
        depth: ``(H, W)`` z-depth; non-finite or <= 0 means invalid.
        focal_px: focal length in pixels.
        tilt_deg: optical axis angle below the horizon (degrees).
        principal_point: ``(cy, cx)`` in pixels; default the image centre
            ``((H - 1) / 2, (W - 1) / 2)``.

    Returns:
        ``(H, W, 3)`` float64 points; NaN where the depth is invalid.
    """
    if not (focal_px > 0 and math.isfinite(focal_px)):
        raise SlopeInputError(f"camera: focal length {focal_px!r} pixels must be positive")
    depth = _check_map("depth map", depth, None)
    h, w = depth.shape
    cy, cx = principal_point if principal_point is not None else ((h - 1) / 2.0, (w - 1) / 2.0)
    z = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    xc = (u - cx) * z / focal_px
    yc = (v - cy) * z / focal_px
    t = math.radians(tilt_deg)
    forward = z * math.cos(t) - yc * math.sin(t)
    up = -yc * math.cos(t) - z * math.sin(t)
    return np.stack([xc, forward, up], axis=-1)


def slope_from_depth(
    depth,
    origins,
    cell_size: int,
    focal_px: float,
    tilt_deg: float,
    principal_point: tuple[float, float] | None = None,
    image_shape=None,
    min_points: int = 3,
) -> np.ndarray:
    """One slope per cell from a stereo depth map: the tilt of the plane that
    fits the cell's 3-D points best (total least squares), batched.

    Args:
        depth: ``(H, W)`` z-depth map (see the module doc for the camera).
        origins: ``(B, 2)`` cell origins; ``cell_size`` their side in pixels.
        focal_px, tilt_deg, principal_point: the pinhole camera.
        image_shape: if given, the depth map must have exactly this shape.
        min_points: cells with fewer valid depths get NaN.

    Returns:
        ``(B,)`` float64 slopes in degrees (NaN: too few valid points).

    Example:
        >>> import numpy as np
        >>> depth = np.full((40, 40), 5.0)  # a wall facing an untilted camera
        >>> slope_from_depth(depth, [[0, 0]], 40, focal_px=50, tilt_deg=0).round(6).tolist()
        [90.0]
    """
    depth = _check_map("depth map", depth, image_shape)
    points = depth_to_points(depth, focal_px, tilt_deg, principal_point)
    windows = np.stack([_cell_windows(points[..., k], origins, cell_size, "depth map") for k in range(3)], -1)
    pts = torch.from_numpy(windows.reshape(len(windows), -1, 3))
    valid = torch.isfinite(pts).all(-1)
    n = valid.sum(-1)
    w = valid.to(pts.dtype)
    pts = torch.where(valid[..., None], pts, torch.zeros((), dtype=pts.dtype))
    mean = (pts * w[..., None]).sum(1) / n.clamp(min=1)[:, None]
    centred = (pts - mean[:, None, :]) * w[..., None]
    cov = centred.transpose(1, 2) @ centred  # (B, 3, 3)
    _, vecs = torch.linalg.eigh(cov)  # ascending eigenvalues
    normal = vecs[:, :, 0]
    slope = torch.rad2deg(torch.arccos(normal[:, 2].abs().clamp(max=1.0)))
    slope = torch.where(n >= max(int(min_points), 3), slope, torch.full_like(slope, float("nan")))
    return slope.numpy()


def resolve_cell_slopes(
    image_shape: tuple[int, int],
    origins,
    cell_size: int,
    *,
    slope: float | None = None,
    slope_map=None,
    depth=None,
    height=None,
    gsd: float | None = None,
    reduce: str = "mean",
    focal_px: float = 600.0,
    tilt_deg: float = 30.0,
    principal_point: tuple[float, float] | None = None,
) -> np.ndarray:
    """The per-cell slope from exactly one of the four slope sources.

    Args:
        image_shape: ``(H, W)`` of the camera image; every map must match it.
        origins, cell_size: the grid cells.
        slope: one slope (degrees) for every cell.
        slope_map: per-pixel slopes (degrees), reduced per cell by ``reduce``.
        depth: z-depth map, plane-fitted per cell (pinhole camera).
        height: height map with ground sample distance ``gsd``.

    Returns:
        ``(B,)`` float64 slopes in degrees (NaN where unknown).

    Raises:
        SlopeInputError: none or several sources, or a map of another size.
    """
    given = [name for name, v in (("slope", slope), ("slope_map", slope_map), ("depth", depth), ("height", height))
             if v is not None]
    if len(given) != 1:
        raise SlopeInputError(
            f"give exactly one of slope, slope_map, depth, height (got {', '.join(given) or 'none'})"
        )
    n = len(np.asarray(origins).reshape(-1, 2))
    if slope is not None:
        value = float(slope)
        if not math.isfinite(value):
            raise SlopeInputError(f"slope: {slope!r} is not a finite number of degrees")
        return np.full(n, value)
    if slope_map is not None:
        return cell_slopes(slope_map, origins, cell_size, reduce, image_shape=image_shape)
    if height is not None:
        if gsd is None:
            raise SlopeInputError("height map: needs its ground sample distance gsd")
        return cell_slopes(slope_from_height(height, gsd, image_shape), origins, cell_size, reduce)
    return slope_from_depth(depth, origins, cell_size, focal_px, tilt_deg, principal_point, image_shape=image_shape)
