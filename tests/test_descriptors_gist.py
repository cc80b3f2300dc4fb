"""GIST: Gabor bank vs scikit-image, descriptor vs a plain scipy reference, invariances."""

import math

import numpy as np
import pytest
import scipy.ndimage as ndi
import torch
from skimage.filters import gabor_kernel as sk_gabor_kernel

from asas_torch.descriptors import GIST, DescriptorInputError, gist
from asas_torch.descriptors.filters import gabor_bank
from _textures import textured_cells


def ref_kernel(sigma, theta, lam, window=6.0):
    r = int(math.ceil(window / 2 * sigma))
    y, x = np.mgrid[-r : r + 1, -r : r + 1].astype(float)
    env = np.exp(-(x**2 + y**2) / (2 * sigma**2)) / (2 * np.pi * sigma**2)
    return env * np.exp(2j * np.pi * (x * np.cos(theta) + y * np.sin(theta)) / lam)


def ref_gist(cell, scales=(1, 2, 4), n=8, wavelength="2sigma", ri="local"):
    """One cell with scipy.ndimage.convolve (mirror borders), mean |response|."""
    hists = []
    for s in scales:
        lam = float(wavelength[:-5]) * s if wavelength.endswith("sigma") else float(wavelength)
        row = []
        for j in range(n):
            k = ref_kernel(s, j * np.pi / n, lam)
            re = ndi.convolve(cell, k.real, mode="mirror")
            im = ndi.convolve(cell, k.imag, mode="mirror")
            row.append(np.hypot(re, im).mean())
        hists.append(row)
    h = np.array(hists)
    if ri == "local":
        h = np.stack([np.roll(r, -int(np.argmax(r))) for r in h])
    elif ri == "global":
        h = np.roll(h, -int(np.argmax(h.sum(0))), axis=1)
    return h.ravel()


def rel_err(a, b):
    return np.abs(np.asarray(a, float) - b).max() / np.abs(b).max()


class TestGaborBank:
    @pytest.mark.parametrize("wavelength", ["4", "16", "2sigma", "4sigma"])
    def test_matches_skimage_gabor_kernel(self, wavelength):
        scales = (1.0, 2.0, 4.0, 6.0)
        for s, stack in zip(scales, gabor_bank(scales, 8, wavelength)):
            lam = float(wavelength[:-5]) * s if wavelength.endswith("sigma") else float(wavelength)
            r = stack.shape[-1] // 2
            assert stack.shape[-1] == 2 * math.ceil(3 * s) + 1
            for j in range(8):
                sk = sk_gabor_kernel(1 / lam, theta=j * np.pi / 8, sigma_x=s, sigma_y=s)
                ky, kx = sk.shape[0] // 2, sk.shape[1] // 2  # skimage's window shrinks off-axis
                ours = stack[j, r - ky : r + ky + 1, r - kx : r + kx + 1]
                np.testing.assert_allclose(ours, sk, rtol=1e-9, atol=1e-12)


class TestGISTReference:
    @pytest.mark.parametrize(
        "kw", [dict(), dict(ri="none", wavelength="8"), dict(ri="global", wavelength="4sigma"),
               dict(scales=(1, 2, 4, 6))]  # the thesis's sigmas
    )
    def test_matches_reference(self, kw):
        cells = textured_cells(2, seed=1)
        ours = gist(torch.from_numpy(cells).float()[:, None], **kw).numpy()
        for i, c in enumerate(cells):
            ref = ref_gist(c, **kw)
            assert rel_err(ours[i] / ours[i].sum(), ref / ref.sum()) < 1e-4

    @pytest.mark.parametrize("conv", ["direct", "fft", "separable", "banded"])
    def test_conv_paths_agree(self, conv):
        x = torch.from_numpy(textured_cells(3, seed=2)).float()[:, None]
        auto = gist(x, ri="none").numpy()
        assert rel_err(gist(x, ri="none", conv=conv).numpy(), auto) < 1e-4


class TestCorrelatePaths:
    """kornia's filter2d (the reference path) and the FFT agree with
    scipy.ndimage's mirror-border correlation."""

    def test_filter2d_fft_equal_ndimage(self):
        from asas_torch.descriptors.filters import FFTBank, correlate_direct, correlate_fft, mr8_bank

        cells = textured_cells(2, seed=6)[:, :30, :40]
        x = torch.from_numpy(cells)[:, None]  # float64
        g = gabor_bank((2.0,), 4, "2sigma")[0]  # complex 13x13
        for bank in (np.concatenate([g.real, g.imag]), mr8_bank((1.0,), 2, 25)):
            w = torch.from_numpy(bank[:, None])
            kornia_out = correlate_direct(x, w)
            r = bank.shape[-1] // 2
            fft_out = correlate_fft(x, FFTBank(bank, (30 + 2 * r, 40 + 2 * r)))
            ref = np.stack([[ndi.correlate(c, k, mode="mirror") for k in bank] for c in cells])
            for out in (kornia_out, fft_out):
                assert out.shape == ref.shape and out.dtype == torch.float64
                np.testing.assert_allclose(out.numpy(), ref, atol=1e-12)


class TestGISTKernel:
    """The fused CPU recombination against the torch ops of the same definition."""

    @pytest.mark.parametrize("n", [8, 5, 6, 1])
    @pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
    def test_equals_torch_ops(self, n, dtype):
        import importlib

        G = importlib.import_module("asas_torch.descriptors.gist")  # the package exports gist()
        bs, h, w = 40, 7, 9
        u = n // 2 + 1
        pairs = [j for j in range(u) if 0 < j and 2 * j != n]
        prod = torch.randn(u, 2 * h * bs, 2 * w, dtype=dtype, generator=torch.Generator().manual_seed(n))
        a = G._recombined_mean_abs(prod, bs, h, w, n, pairs)
        b = G._recombined_mean_abs_torch(prod, bs, h, w, n, pairs)
        assert a.shape == (bs, n) and a.dtype == dtype
        assert torch.allclose(a, b, rtol=1e-5 if dtype == torch.float32 else 1e-12)

    @pytest.mark.parametrize("n", [8, 6, 5, 2, 1])
    def test_skipped_products_are_zero(self, n):
        # The buffered products skip theta = 0's imaginary column and theta =
        # 90 deg's imaginary row products; they equal the full products.
        import importlib

        G = importlib.import_module("asas_torch.descriptors.gist")
        scale = G._GaborScale(gabor_bank((2.0,), n, "2sigma")[0])
        assert scale.real_factors() == (True, n % 2 == 0)
        bs, h, w = 3, 20, 24
        x = torch.from_numpy(textured_cells(bs, size=24, seed=n))[:, :h].transpose(0, 1).reshape(h, bs * w)
        cst, rst, _ = scale.matrices(h, w)
        full = torch.bmm(torch.mm(cst, x).view(rst.shape[0], 2 * h * bs, w), rst)
        u = rst.shape[0]
        bufs = (torch.full((u * 2 * h * bs * w,), 7.0, dtype=torch.float64),
                torch.full((u * 2 * h * bs * 2 * w,), 7.0, dtype=torch.float64))  # stale values must not leak
        ours = G._separable_products_into(x, cst, rst, scale.real_factors(), bufs, bs, h, w)
        torch.testing.assert_close(ours, full, rtol=0, atol=1e-12)

    def test_torch_path_matches_reference(self, monkeypatch):
        import importlib

        G = importlib.import_module("asas_torch.descriptors.gist")
        monkeypatch.setattr(G, "_recombined_mean_abs", G._recombined_mean_abs_torch)
        cells = textured_cells(2, seed=1)
        ours = gist(torch.from_numpy(cells).float()[:, None], conv="separable").numpy()
        for i, c in enumerate(cells):
            ref = ref_gist(c)
            assert rel_err(ours[i] / ours[i].sum(), ref / ref.sum()) < 1e-4


class TestGISTBandedKernel:
    """The banded CPU kernel (``conv="auto"`` on the CPU) filters each cell
    itself: equal to scipy.ndimage's mirror-border correlation, per
    orientation, in float64."""

    @pytest.mark.parametrize("n", [8, 5, 6, 2, 1])
    @pytest.mark.parametrize("size", [(50, 50), (25, 31), (40, 27)])
    def test_equals_ndimage_float64(self, n, size):
        cells = textured_cells(3, size=max(size), seed=n)[:, : size[0], : size[1]]
        for sigma in (1.0, 4.0):
            if 2 * math.ceil(3 * sigma) + 1 > min(size):
                continue
            ours = gist(torch.from_numpy(cells)[:, None], scales=(sigma,), n_orientations=n, ri="none",
                        conv="banded")
            assert ours.dtype == torch.float64
            for i, c in enumerate(cells):
                ref = [np.abs(ndi.correlate(c, k.real, mode="mirror") + 1j * ndi.correlate(c, k.imag, mode="mirror"))
                       .mean() for k in gabor_bank((sigma,), n, "2sigma")[0]]
                np.testing.assert_allclose(ours[i].numpy(), ref, rtol=1e-12)

    def test_float32_and_threads(self):
        # 64 cells take the parallel kernel on 2 threads, 8 the serial one;
        # float32 computes in float32 and stays within its rounding.
        x = torch.from_numpy(textured_cells(64, size=50, seed=9))[:, None]
        ref = gist(x, ri="none", conv="direct")
        threads = torch.get_num_threads()
        try:
            torch.set_num_threads(2)
            many = gist(x.float(), ri="none", conv="banded")
            torch.set_num_threads(1)
            few = gist(x[:8].float(), ri="none", conv="banded")
        finally:
            torch.set_num_threads(threads)
        assert many.dtype == torch.float32
        assert rel_err(many.double().numpy(), ref.numpy()) < 1e-5
        torch.testing.assert_close(few, many[:8], rtol=1e-6, atol=0)

    def test_blocks_of_cells_are_independent(self):
        # The kernel filters LANES cells at a time, one per vector lane (the
        # last block padded with its last cell): a cell's result does not
        # depend on its block, its lane or the cells beside it, in float32
        # too, and the serial and parallel kernels agree bit for bit.
        from asas_torch.kernels.gabor import LANES

        x = torch.from_numpy(textured_cells(2 * LANES + 3, size=50, seed=4)).float()[:, None]
        threads = torch.get_num_threads()
        try:
            torch.set_num_threads(2)
            every = gist(x, ri="none", conv="banded")
            shifted = gist(x[3:], ri="none", conv="banded")  # each cell in another lane
            torch.set_num_threads(1)
            serial = gist(x, ri="none", conv="banded")
            one = torch.cat([gist(x[i : i + 1], ri="none", conv="banded") for i in range(len(x))])
        finally:
            torch.set_num_threads(threads)
        torch.testing.assert_close(every, one, rtol=0, atol=0)
        torch.testing.assert_close(every[3:], shifted, rtol=0, atol=0)
        torch.testing.assert_close(every, serial, rtol=0, atol=0)
        assert gist(x[:0], ri="none", conv="banded").shape == (0, 24)

    def test_auto_takes_it_on_cpu(self):
        import importlib

        G = importlib.import_module("asas_torch.descriptors.gist")
        assert G._path("auto", fused=True) == "banded"  # every kernel size (the GEMMs lose even at sigma 6)
        assert G._path("auto", fused=False) == "separable"
        assert G._path("fft", fused=True) == "fft"
        x = torch.rand(2, 1, 30, 30, requires_grad=True)
        out = gist(x)  # autograd: the separable GEMMs, differentiable
        out.sum().backward()
        assert x.grad is not None and torch.isfinite(x.grad).all()
        with pytest.raises(ValueError, match="banded"):
            gist(x, conv="banded")

    def test_nan_pixel_spoils_only_its_cell(self):
        x = torch.rand(3, 1, 50, 50)
        x[1, 0, 20, 30] = float("nan")
        out = GIST()._describe(x)  # past the module's input check: the kernel's own behaviour
        assert torch.isnan(out[1]).all() and torch.isfinite(out[[0, 2]]).all()


class TestGISTInvariance:
    def test_rot90_local_ri(self):
        cells = textured_cells(3, seed=3)
        rot = np.stack([np.rot90(c) for c in cells]).copy()
        for ri, same in [("local", True), ("global", True), ("none", False)]:
            m = GIST(ri=ri)
            a = m(torch.from_numpy(cells).float()[:, None]).numpy()
            b = m(torch.from_numpy(rot).float()[:, None]).numpy()
            assert (rel_err(b, a) < 1e-4) == same, ri

    def test_constant_cell(self):
        # A constant c stays constant under mirror padding, so each bin is
        # c * |sum of the kernel| (the Gabor's small DC part), exactly.
        d = GIST(ri="none")(torch.full((1, 1, 50, 50), 0.5, dtype=torch.float64)).numpy()[0]
        expected = [0.5 * abs(ref_kernel(s, j * np.pi / 8, 2 * s).sum()) for s in (1, 2, 4) for j in range(8)]
        np.testing.assert_allclose(d, expected, rtol=1e-6)


class TestGISTModule:
    def test_shape_function_module(self):
        x = torch.rand(3, 1, 40, 40)
        m = GIST()
        assert m(x).shape == (3, 24) and m.out_dim == 24 and m.min_size == 25
        assert torch.equal(m(x), gist(x))
        assert m.kernels.shape == (24, 25, 25) and not any(True for _ in m.parameters())
        # nothing registered that the module would not compute with
        assert not any(True for _ in m.buffers()) and m.state_dict() == {}
        # the bank as built: scale 1 (7x7) in the centre of the zero-padded stack
        np.testing.assert_array_equal(m.kernels[:8, 9:16, 9:16].numpy(), gabor_bank((1.0,), 8, "2sigma")[0])

    def test_too_small_and_bad_options(self):
        with pytest.raises(DescriptorInputError, match=r"smaller than the largest filter support 37x37"):
            GIST(scales=(1, 2, 4, 6))(torch.rand(2, 1, 30, 30))
        with pytest.raises(DescriptorInputError, match=r"smaller than the largest filter support 25x25"):
            GIST()(torch.rand(2, 1, 20, 20))
        with pytest.raises(ValueError, match="wavelength='3sigma'"):
            GIST(wavelength="3sigma")

    def test_gradcheck(self):
        x = torch.rand(1, 1, 13, 13, dtype=torch.float64, requires_grad=True)
        for conv in ("direct", "separable"):
            f = lambda t: gist(t, scales=(1.0, 2.0), ri="none", conv=conv)  # noqa: E731
            assert torch.autograd.gradcheck(f, (x,), eps=1e-6, atol=1e-5, fast_mode=True)
