"""Slope per cell: slope maps, a single slope, height maps, depth maps."""

import math

import numpy as np
import pytest

from asas_torch.pipeline.slope import (
    SlopeInputError,
    cell_slopes,
    depth_to_points,
    resolve_cell_slopes,
    slope_from_depth,
    slope_from_height,
)


def _grid_origins(h, w, s, top=0):
    return np.array([(top + r, c) for r in range(0, h - top - s + 1, s) for c in range(0, w - s + 1, s)])


class TestCellSlopes:
    def test_mean_and_max_match_numpy_reference(self):
        rng = np.random.default_rng(0)
        smap = rng.uniform(0, 30, (40, 60))
        origins = _grid_origins(40, 60, 10, top=10)
        mean = cell_slopes(smap, origins, 10, "mean")
        mx = cell_slopes(smap, origins, 10, "max")
        ref_mean = [smap[r:r + 10, c:c + 10].mean() for r, c in origins]
        ref_max = [smap[r:r + 10, c:c + 10].max() for r, c in origins]
        np.testing.assert_allclose(mean, ref_mean, rtol=1e-12)
        np.testing.assert_allclose(mx, ref_max, rtol=1e-12)
        assert len(mean) == 3 * 6

    def test_nan_pixels_are_ignored_and_all_nan_cell_is_nan(self):
        smap = np.full((20, 20), 10.0)
        smap[0:10, 0:5] = np.nan  # half of cell (0, 0)
        smap[0:10, 10:20] = np.inf  # all of cell (0, 1): not finite -> no slope
        smap[10:20, 0:10] = 4.0
        out = cell_slopes(smap, _grid_origins(20, 20, 10), 10)
        assert out[0] == pytest.approx(10.0)
        assert math.isnan(out[1])
        assert out[2] == pytest.approx(4.0)

    def test_map_of_another_size_is_refused_naming_both_shapes(self):
        with pytest.raises(SlopeInputError, match=r"slope map: shape \(30, 20\) does not match the image's \(20, 20\)"):
            cell_slopes(np.zeros((30, 20)), [[0, 0]], 10, image_shape=(20, 20))

    def test_unknown_reduce_lists_the_allowed_values(self):
        with pytest.raises(ValueError, match="mean, max"):
            cell_slopes(np.zeros((10, 10)), [[0, 0]], 10, "median")


class TestHeight:
    @pytest.mark.parametrize("alpha", [0.0, 7.5, 31.0])
    def test_inclined_plane_gives_its_angle(self, alpha):
        gsd = 0.02
        yy, xx = np.mgrid[0:30, 0:40] * gsd
        # rising along rows and columns: total gradient tan(alpha)
        a = math.tan(math.radians(alpha))
        z = a * (0.6 * yy + 0.8 * xx)
        slope = slope_from_height(z, gsd)
        np.testing.assert_allclose(slope, alpha, atol=1e-9)

    def test_bad_gsd(self):
        with pytest.raises(SlopeInputError, match="gsd"):
            slope_from_height(np.zeros((5, 5)), 0.0)


def _ray_cast_plane(h, w, f, tilt, normal, point):
    """z-depth of a plane seen by the pinhole camera, by ray-plane
    intersection (independent of the plane fit)."""
    v, u = np.mgrid[0:h, 0:w].astype(float)
    cy, cx = (h - 1) / 2, (w - 1) / 2
    xc, yc, zc = (u - cx) / f, (v - cy) / f, np.ones_like(u)
    t = math.radians(tilt)
    d = np.stack([xc, zc * math.cos(t) - yc * math.sin(t), -yc * math.cos(t) - zc * math.sin(t)], -1)
    lam = (np.dot(normal, point)) / (d @ normal)
    return np.where(lam > 0, lam, np.nan)  # z-depth: zc = 1 along each ray


class TestDepth:
    @pytest.mark.parametrize("tilt", [20.0, 35.0])
    @pytest.mark.parametrize("alpha", [0.0, 12.0, 25.0])
    def test_ground_plane_rising_ahead(self, tilt, alpha):
        a = math.radians(alpha)
        normal = np.array([0.0, -math.sin(a), math.cos(a)])
        depth = _ray_cast_plane(120, 160, 150.0, tilt, normal, np.array([0.0, 0.0, -1.2]))
        origins = _grid_origins(120, 160, 20, top=60)
        slopes = slope_from_depth(depth, origins, 20, focal_px=150.0, tilt_deg=tilt)
        np.testing.assert_allclose(slopes, alpha, atol=1e-6)

    def test_cross_slope_and_points_lie_on_the_plane(self):
        b = math.radians(18.0)
        normal = np.array([math.sin(b), 0.0, math.cos(b)])
        p0 = np.array([0.0, 0.0, -1.0])
        depth = _ray_cast_plane(80, 100, 90.0, 30.0, normal, p0)
        pts = depth_to_points(depth, 90.0, 30.0)
        ok = np.isfinite(pts).all(-1)
        np.testing.assert_allclose((pts[ok] - p0) @ normal, 0.0, atol=1e-9)
        slopes = slope_from_depth(depth, _grid_origins(80, 100, 20, top=40), 20, 90.0, 30.0)
        np.testing.assert_allclose(slopes, 18.0, atol=1e-6)

    def test_invalid_depths_ignored_and_too_few_points_nan(self):
        a = math.radians(10.0)
        normal = np.array([0.0, -math.sin(a), math.cos(a)])
        depth = _ray_cast_plane(40, 40, 60.0, 30.0, normal, np.array([0.0, 0.0, -1.0]))
        depth[20:40, 0:20] = 0.0  # cell fully invalid
        depth[20:40, 20:30] = np.nan  # cell half invalid
        out = slope_from_depth(depth, [[20, 0], [20, 20]], 20, 60.0, 30.0)
        assert math.isnan(out[0])
        assert out[1] == pytest.approx(10.0, abs=1e-6)


class TestResolve:
    def test_single_slope_for_every_cell(self):
        out = resolve_cell_slopes((20, 20), _grid_origins(20, 20, 10), 10, slope=14.5)
        np.testing.assert_array_equal(out, [14.5] * 4)

    def test_exactly_one_source(self):
        with pytest.raises(SlopeInputError, match="exactly one"):
            resolve_cell_slopes((20, 20), [[0, 0]], 10)
        with pytest.raises(SlopeInputError, match="slope, slope_map"):
            resolve_cell_slopes((20, 20), [[0, 0]], 10, slope=1.0, slope_map=np.zeros((20, 20)))

    def test_depth_of_another_size(self):
        with pytest.raises(SlopeInputError, match=r"depth map: shape \(10, 20\)"):
            resolve_cell_slopes((20, 20), [[0, 0]], 10, depth=np.ones((10, 20)))

    def test_non_finite_single_slope(self):
        with pytest.raises(SlopeInputError, match="not a finite"):
            resolve_cell_slopes((20, 20), [[0, 0]], 10, slope=float("nan"))
