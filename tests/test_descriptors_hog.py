"""HOG: equality with a plain numpy/scikit-image reference, invariances, options."""

import math

import numpy as np
import pytest
import torch
from skimage.transform import resize as sk_resize

from asas_torch.descriptors import HOG, DescriptorInputError, hog, mirror_symmetric, rotate_invariant
from asas_torch.descriptors.hog import hog_scale_sizes
from _textures import textured_cells


def _ref_bins(cell, scales, n, ri, resize, magnitude):
    """One cell's rotated bins, ``(S, n)``, the thesis's algorithm written plainly (numpy + skimage)."""
    width = 180.0 / n
    hists = []
    for s, m in zip(scales, hog_scale_sizes(cell.shape[0], scales, resize)):
        img = sk_resize(cell, (m, m), order=1, anti_aliasing=True, mode="reflect")
        p = np.pad(img, 1, mode="edge")
        dx = p[1:-1, 2:] - p[1:-1, :-2]
        dy = p[2:, 1:-1] - p[:-2, 1:-1]
        mag = np.hypot(dx, dy)
        ang = np.degrees(np.arctan2(dy, dx)) % 180.0
        ang[ang >= 180.0 - width / 2] -= 180.0  # bin 0 wraps around 180
        edges = -width / 2 + width * np.arange(n + 1)
        hst, _ = np.histogram(ang, bins=edges, weights=mag)
        hists.append(hst / (m * m) if magnitude == "mean" else hst)
    h = np.stack(hists)
    if ri == "local":
        h = np.stack([np.roll(r, -int(np.argmax(r))) for r in h])
    elif ri == "global":
        h = np.roll(h, -int(np.argmax(h.sum(0))), axis=1)
    return h


def ref_hog(cell, scales=(1, 2, 4), n=8, ri="local", normalize="none", resize="1/sigma", magnitude="mean",
            mirror=True):
    """The reference descriptor; ``mirror``: the mean of the cell's and its
    mirror image's (the definition, not the bin reflection the code uses)."""
    d = _ref_bins(cell, scales, n, ri, resize, magnitude).ravel()
    if mirror:
        d = (d + _ref_bins(cell[:, ::-1].copy(), scales, n, ri, resize, magnitude).ravel()) / 2
    if normalize == "l1":
        d = d / max(d.sum(), 1e-12)
    elif normalize == "l2":
        d = d / max(np.linalg.norm(d), 1e-12)
    return d


@pytest.fixture(params=["kernel", "torch"])
def backend(request, monkeypatch):
    """Run a test through the fused CPU kernel and through the torch ops."""
    import importlib

    hog_module = importlib.import_module("asas_torch.descriptors.hog")  # the package exports hog()
    if request.param == "torch":
        monkeypatch.setattr(hog_module, "fused_cpu", lambda x: False)
    return request.param


def rel_err(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return np.abs(a - b).max() / np.abs(b).max()


@pytest.mark.usefixtures("backend")
class TestHOGReference:
    @pytest.mark.parametrize(
        "kw",
        [
            dict(),
            dict(ri="none"),
            dict(ri="global", normalize="l1"),
            dict(normalize="l2", resize="0.5/sigma"),
            dict(magnitude="sum", ri="none"),
            dict(scales=(0.5, 1, 1.5, 2)),
            dict(mirror=False),
            dict(mirror=False, ri="none", scales=(1, 2, 4, 6)),  # the thesis's HOG
            dict(mirror=False, ri="global", normalize="l2"),
        ],
    )
    def test_matches_reference_float64(self, kw):
        cells = textured_cells(4, seed=1)
        ours = hog(torch.from_numpy(cells)[:, None], **kw).numpy()
        for i, c in enumerate(cells):
            ref = ref_hog(c, **kw)
            d1, d2 = ours[i] / np.abs(ours[i]).sum(), ref / np.abs(ref).sum()
            assert rel_err(d1, d2) < 1e-4

    @pytest.mark.parametrize("n", [5, 6])
    def test_other_orientation_counts(self, n):
        cells = textured_cells(2, seed=7)
        ours = hog(torch.from_numpy(cells)[:, None], n_orientations=n).numpy()
        assert ours.shape == (2, 3 * n)
        for i, c in enumerate(cells):
            ref = ref_hog(c, n=n)
            assert rel_err(ours[i] / ours[i].sum(), ref / ref.sum()) < 1e-4

    def test_float32_matches_reference(self):
        cells = textured_cells(6, seed=2)
        ours = HOG()(torch.from_numpy(cells).float()[:, None]).numpy()
        for i, c in enumerate(cells):
            ref = ref_hog(c)
            assert rel_err(ours[i] / ours[i].sum(), ref / ref.sum()) < 1e-4

    def test_hand_made_ramp(self):
        # A horizontal ramp: all gradient at 0 deg; with the replicated border
        # dx = 2 * slope inside and 1 * slope on the two border columns.
        x = torch.linspace(0, 1, 50, dtype=torch.float64).repeat(50, 1)[None, None]
        d = hog(x, scales=(1,), ri="none", magnitude="sum")
        slope = 1 / 49
        expected = 50 * (48 * 2 * slope + 2 * slope)
        assert d[0, 0].item() == pytest.approx(expected, rel=1e-9)
        assert d[0, 1:].abs().max().item() < 1e-12
        # The same ramp vertically lands in the 90-degree bin (bin 4).
        d = hog(x.transpose(-1, -2), scales=(1,), ri="none", magnitude="sum")
        assert d[0, 4].item() == pytest.approx(expected, rel=1e-9)

    def test_bin_centres_and_wrap(self):
        # Gradients at exactly k * 22.5 deg fall in bin k; 175 deg wraps to bin 0.
        size = 50
        yy, xx = np.mgrid[0:size, 0:size].astype(float)
        for deg, expected_bin in [(0, 0), (22.5, 1), (45, 2), (90, 4), (157.5, 7), (175, 0), (-45, 6), (-30, 7)]:
            a = math.radians(deg)
            img = (xx * math.cos(a) + yy * math.sin(a)) / 200 + 0.5
            d = hog(torch.from_numpy(img)[None, None], scales=(1,), ri="none", mirror=False)
            assert int(d[0].argmax()) == expected_bin, deg
            # Mirror symmetry halves that bin's mass onto its reflection -k.
            m = hog(torch.from_numpy(img)[None, None], scales=(1,), ri="none")[0]
            assert m[expected_bin].item() == pytest.approx(m[-expected_bin % 8].item(), rel=1e-6)
            assert (m[expected_bin] + m[-expected_bin % 8]).item() == pytest.approx(
                d[0, expected_bin].item() * (1 if expected_bin % 4 else 2), rel=1e-6)


def orientation_sums(img, n):
    """One scale through the fused kernel: ``(B, m, n)`` -> ``(B, n)``."""
    from asas_torch.kernels import hog_histograms

    return hog_histograms((img,), n, (1.0,))[:, 0]


class TestHOGKernel:
    """The fused CPU kernel against the torch ops of the same definition."""

    def test_equals_torch_ops(self):
        from asas_torch.descriptors.hog import _orientation_hist_torch

        x = torch.from_numpy(textured_cells(40, seed=11, size=33))
        for n in (8, 5, 1, 2, 3, 12, 16):  # 12 and 16: two passes of four edges
            a, b = orientation_sums(x, n), _orientation_hist_torch(x, n)
            assert a.dtype == torch.float64 and a.shape == (40, n)
            assert torch.allclose(a, b, rtol=1e-9, atol=1e-9)
            a32, b32 = orientation_sums(x.float(), n), _orientation_hist_torch(x.float(), n)
            assert a32.dtype == torch.float32
            assert rel_err(a32.numpy(), b32.numpy()) < 1e-5

    def test_gradients_are_replicated_central_differences(self):
        # The torch path's gradients (kornia's spatial_gradient, "diff",
        # unnormalised) against the definition written out in numpy.
        from kornia.filters import spatial_gradient

        from asas_torch.descriptors.hog import _gradients

        x = torch.from_numpy(textured_cells(3, seed=12, size=20))
        dx, dy = _gradients(x)
        p = np.pad(x.numpy(), ((0, 0), (1, 1), (1, 1)), mode="edge")
        np.testing.assert_array_equal(dx.numpy(), p[:, 1:-1, 2:] - p[:, 1:-1, :-2])
        np.testing.assert_array_equal(dy.numpy(), p[:, 2:, 1:-1] - p[:, :-2, 1:-1])
        half = spatial_gradient(x[:, None], mode="diff")[:, 0]  # kornia's default: normalised, half of it
        torch.testing.assert_close(2 * half[:, 0], dx, rtol=0, atol=1e-15)

    def test_several_scales_in_one_call(self):
        from asas_torch.kernels import hog_histograms

        imgs = [torch.rand(40, 50, 50), torch.rand(40, 12, 12), torch.rand(40, 8, 3)]
        out = hog_histograms(imgs, 8, [0.5, 1.0, 2.0])
        assert out.shape == (40, 3, 8) and out.dtype == torch.float32
        for s, (img, f) in enumerate(zip(imgs, [0.5, 1.0, 2.0])):
            assert torch.allclose(out[:, s], orientation_sums(img, 8) * f, rtol=1e-6, atol=1e-7)
        with pytest.raises(ValueError, match="share dtype and batch size"):
            hog_histograms([torch.rand(4, 5, 5), torch.rand(3, 5, 5)], 8, [1.0, 1.0])
        with pytest.raises(ValueError, match="at least 2x2"):
            hog_histograms([torch.rand(4, 1, 5)], 8, [1.0])

    @pytest.mark.parametrize("mirror", [False, True])
    @pytest.mark.parametrize("ri", ["none", "local", "global"])
    @pytest.mark.parametrize("constant_scale", [-1, 0, 2])
    def test_finish_equals_torch_ops(self, ri, constant_scale, mirror):
        from asas_torch.kernels import hog_finish

        g = torch.Generator().manual_seed(3)
        for dtype in (torch.float32, torch.float64):
            h = torch.rand(50, 4, 8, generator=g, dtype=dtype)
            h[5, 2] = 0.0  # an all-zero scale: the cell is constant iff it is the marking one
            h[7, 0] = 0.0
            h[9, 1] = h[9, 1, 3]  # ties: the first maximum wins
            want = h.clone()
            if constant_scale >= 0:
                want[want[:, constant_scale].sum(1) == 0] = 0.0
            want = rotate_invariant(want, ri)
            want = (mirror_symmetric(want) if mirror else want).flatten(1)
            got = hog_finish(h, constant_scale, ri, mirror)
            assert got.dtype == dtype and torch.equal(got, want)
            assert (got[5].abs().sum() == 0) == (constant_scale == 2)
        with pytest.raises(ValueError, match="ri='both'"):
            hog_finish(h, -1, "both")

    @pytest.mark.parametrize("size, scales", [(50, (1, 2, 4)), (50, (1, 2, 4, 6)), (33, (2, 4)), (20, (0.5, 1, 1.5, 2))])
    def test_separable_resize_equals_the_matrix_products(self, size, scales):
        # Both passes of the resize done in the kernel (banded) against the
        # full matrix products R x C^T, then the same binning: equal to
        # rounding; upscaled (0.5) and non-resized scales included.
        from asas_torch.descriptors.hog import _column_matrices, _resize_plan
        from asas_torch.kernels import banded_rows_apply, hog_histograms, hog_histograms_separable

        plan = _resize_plan(size, size, tuple(float(v) for v in scales), "1/sigma")
        for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 2e-6)):
            x = torch.from_numpy(textured_cells(40, size=size, seed=13)).to(dtype)
            rows = [torch.from_numpy(r).to(dtype) for r in plan.rows.values()]
            cols = _column_matrices(torch.from_numpy(plan.cols).to(dtype), plan.widths)
            assert banded_rows_apply(rows) and banded_rows_apply(cols)
            smalls, k = [], 0
            for same in plan.identity:
                smalls.append(x if same else rows[k] @ x @ cols[k].T)
                k += not same
            f = [1.0 / (s.shape[1] * s.shape[2]) for s in smalls]
            got = hog_histograms_separable(x, rows, cols, plan.identity, 8, f)
            want = hog_histograms(smalls, 8, f)
            assert got.dtype == dtype and got.shape == (40, len(scales), 8)
            assert rel_err(got.numpy(), want.numpy()) < tol
        threads = torch.get_num_threads()
        try:  # the serial kernel (one thread) gives the parallel one's numbers
            torch.set_num_threads(1)
            one = hog_histograms_separable(x, rows, cols, plan.identity, 8, f)
        finally:
            torch.set_num_threads(threads)
        assert torch.equal(one, got)

    def test_non_square_cells(self):
        # Rows and columns have their own bands: a 50 x 30 cell against the
        # matrix products.
        from asas_torch.descriptors.hog import _column_matrices, _resize_plan
        from asas_torch.kernels import hog_histograms, hog_histograms_separable

        plan = _resize_plan(50, 30, (1.0, 2.0, 4.0), "1/sigma")
        x = torch.rand(16, 50, 30, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
        rows = [torch.from_numpy(r) for r in plan.rows.values()]
        cols = _column_matrices(torch.from_numpy(plan.cols), plan.widths)
        smalls = [x] + [rows[k] @ x @ cols[k].T for k in range(2)]
        f = [1.0] * 3
        want = hog_histograms(smalls, 8, f)
        assert rel_err(hog_histograms_separable(x, rows, cols, plan.identity, 8, f).numpy(), want.numpy()) < 1e-12

    def test_bands_need_four_rows(self):
        from asas_torch.kernels import banded_rows_apply, hog_histograms_separable

        assert not banded_rows_apply([torch.rand(6, 3)])
        with pytest.raises(ValueError, match="longer than the cells"):
            hog_histograms_separable(torch.rand(2, 3, 3), [torch.rand(6, 3)], [torch.rand(6, 3)], (True, False),
                                     8, [1.0, 1.0])
        # Such cells take the row products instead, with the torch ops' numbers.
        import importlib

        hog_module = importlib.import_module("asas_torch.descriptors.hog")
        x = torch.from_numpy(textured_cells(3, size=3, seed=14))[:, None]
        fused = hog(x, scales=(1, 0.5), ri="none")
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(hog_module, "fused_cpu", lambda t: False)
            torch_ops = hog(x, scales=(1, 0.5), ri="none")
        assert fused.shape == (3, 16) and fused.abs().sum() > 0
        torch.testing.assert_close(fused, torch_ops, rtol=1e-9, atol=1e-12)

    def test_serial_equals_parallel(self):
        x = torch.rand(64, 20, 17)
        threads = torch.get_num_threads()
        try:
            torch.set_num_threads(1)
            one = orientation_sums(x, 8)
            torch.set_num_threads(2)
            two = orientation_sums(x, 8)
        finally:
            torch.set_num_threads(threads)
        assert torch.equal(one, two)

    def test_chunks_cover_every_cell_once(self):
        # The parallel kernels' chunks of cells (kernels._common.chunk) for
        # the counts run() passes: at most one chunk per cell.
        from asas_torch.kernels._common import chunk

        for n in range(1, 70):
            for n_chunks in range(1, min(n, 24) + 1):
                seen = [i for c in range(n_chunks) for i in range(*chunk(c, n, n_chunks))]
                assert seen == list(range(n)), (n, n_chunks)


class TestHOGInvariance:
    def test_rot90_local_ri(self):
        cells = textured_cells(4, seed=3)
        rot = np.stack([np.rot90(c) for c in cells]).copy()
        m = HOG(ri="local")
        a, b = m(torch.from_numpy(cells).float()[:, None]), m(torch.from_numpy(rot).float()[:, None])
        assert rel_err(b.numpy(), a.numpy()) < 1e-4
        m = HOG(ri="none")
        a, b = m(torch.from_numpy(cells).float()[:, None]), m(torch.from_numpy(rot).float()[:, None])
        assert rel_err(b.numpy(), a.numpy()) > 0.05

    @pytest.mark.parametrize("ri", ["none", "local", "global"])
    def test_mirror_image_gives_the_same_descriptor(self, ri):
        cells = torch.from_numpy(textured_cells(4, seed=8)).float()[:, None]
        for flip in ((3,), (2,)):  # left-right and up-down
            a, b = HOG(ri=ri)(cells), HOG(ri=ri)(cells.flip(flip))
            assert rel_err(b.numpy(), a.numpy()) < 1e-5
            a, b = HOG(ri=ri, mirror=False)(cells), HOG(ri=ri, mirror=False)(cells.flip(flip))
            assert rel_err(b.numpy(), a.numpy()) > 0.05

    def test_local_ri_with_mirror_is_invariant_to_all_eight_symmetries(self):
        cells = torch.from_numpy(textured_cells(3, seed=9)).float()[:, None]
        base = HOG()(cells)
        for k in range(4):
            for flip in (False, True):
                v = torch.rot90(cells, k, (2, 3))
                v = v.flip(3) if flip else v
                assert rel_err(HOG()(v.contiguous()).numpy(), base.numpy()) < 1e-4

    @pytest.mark.usefixtures("backend")  # the fused kernel and the torch ops
    @pytest.mark.parametrize("kw", [dict(), dict(scales=(2, 4)), dict(scales=(1, 2, 4, 6), mirror=False, ri="none"),
                                    dict(normalize="l2", ri="global"), dict(magnitude="sum", normalize="l1")])
    def test_any_nonfinite_pixel_is_refused_naming_its_cell(self, kw):
        # HOG skips the input scan (nonfinite_propagates): a NaN or inf
        # anywhere, even in an otherwise constant cell or at a corner, must
        # still make the output non-finite and so raise, naming the cell.
        rng = np.random.default_rng(4)
        m = HOG(**kw)
        for trial in range(24):
            x = torch.rand(6, 1, 50, 50)
            x[3] = 0.25 if trial % 3 == 0 else x[3]  # a constant cell
            bad = int(rng.integers(0, 6))
            i, j = (rng.integers(0, 50, 2) if trial % 4 else rng.choice([0, 49], 2)).tolist()
            x[bad, 0, i, j] = (float("nan"), float("inf"), -float("inf"))[trial % 3]
            with pytest.raises(DescriptorInputError, match=rf"NaN or inf.*\[{bad}\]"):
                m(x)
        x = torch.rand(4, 1, 50, 50)
        assert torch.isfinite(m(x)).all()  # and finite cells pass

    def test_mirror_symmetric_hand_made(self):
        h = torch.tensor([[[4.0, 2, 0, 0], [1, 0, 3, 5]]])
        # bin j with bin -j mod 4: 0 and 2 are their own reflections, 1 <-> 3
        assert mirror_symmetric(h).tolist() == [[[4, 1, 0, 1], [1, 2.5, 3, 2.5]]]

    def test_rot90_global_ri(self):
        cells = textured_cells(3, seed=4)
        rot = np.stack([np.rot90(c, 3) for c in cells]).copy()
        m = HOG(ri="global")
        a, b = m(torch.from_numpy(cells).float()[:, None]), m(torch.from_numpy(rot).float()[:, None])
        assert rel_err(b.numpy(), a.numpy()) < 1e-4

    @pytest.mark.parametrize("normalize", ["none", "l1", "l2"])
    @pytest.mark.parametrize("scales", [(1, 2, 4, 6), (2, 4)])  # with and without the cell's own size
    def test_constant_cell_is_zero(self, normalize, scales):
        x = torch.rand(3, 1, 50, 50)
        x[1] = 0.7  # a constant cell between two textured ones
        d = HOG(scales=scales, normalize=normalize)(x)
        assert torch.isfinite(d).all() and d[1].abs().max() == 0
        assert (d[[0, 2]].abs().sum(1) > 0).all()

    def test_normalisations(self):
        x = torch.from_numpy(textured_cells(3, seed=5)).float()[:, None]
        assert torch.allclose(HOG(normalize="l1")(x).sum(1), torch.ones(3), atol=1e-6)
        assert torch.allclose(HOG(normalize="l2")(x).norm(dim=1), torch.ones(3), atol=1e-6)

    def test_rotate_invariant_hand_made(self):
        h = torch.tensor([[[0.0, 3, 1, 0], [2, 0, 0, 5]]])
        assert rotate_invariant(h, "local").tolist() == [[[3, 1, 0, 0], [5, 2, 0, 0]]]
        # sum = [2, 3, 1, 5] -> shift 3 for both scales
        assert rotate_invariant(h, "global").tolist() == [[[0, 0, 3, 1], [5, 2, 0, 0]]]
        assert torch.equal(rotate_invariant(h, "none"), h)


class TestHOGModule:
    def test_shape_and_module_equals_function(self):
        x = torch.rand(5, 1, 50, 50)
        m = HOG(ri="global", normalize="l2")
        assert m(x).shape == (5, 24) and m.out_dim == 24
        assert torch.equal(m(x), hog(x, ri="global", normalize="l2"))

    def test_non_contiguous_input(self):
        x = torch.rand(3, 1, 50, 50)
        xt = x.transpose(-1, -2)
        assert not xt.is_contiguous()
        assert torch.allclose(HOG()(xt), HOG()(xt.contiguous()))

    def test_sizes(self):
        assert hog_scale_sizes(50, (1, 2, 4, 6)) == [50, 25, 12, 8]
        assert hog_scale_sizes(50, (1, 2, 4, 6), "0.5/sigma") == [25, 12, 6, 4]

    def test_gradcheck(self):
        x = torch.rand(1, 1, 10, 10, dtype=torch.float64, requires_grad=True)
        f = lambda t: hog(t, scales=(1, 2), ri="none")  # noqa: E731
        assert torch.autograd.gradcheck(f, (x,), eps=1e-7, atol=1e-5, fast_mode=True)

    def test_bad_options(self):
        with pytest.raises(ValueError, match="normalize='l3'.*'l1'"):
            HOG(normalize="l3")
        with pytest.raises(ValueError, match="ri="):
            HOG(ri="both")
        with pytest.raises(DescriptorInputError, match="smaller than the largest filter support"):
            HOG()(torch.rand(1, 1, 10, 10))
