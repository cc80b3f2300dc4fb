"""MR8 Textons: bank properties, responses vs scipy.ndimage, k-means, histograms, persistence."""

import math

import numpy as np
import pytest
import scipy.ndimage as ndi
from scipy.signal import fftconvolve
import torch

from asas_torch.descriptors import MR8, NotFittedError, TextonDictionary, Textons, mr8_responses
from asas_torch.descriptors.filters import mr8_bank
from _textures import textured_cells


def ref_mr8(cell, bank):
    """All 38 filters (scipy fftconvolve on the mirror-padded cell) and the maxima."""
    r = bank.shape[-1] // 2
    padded = np.pad(cell, r, mode="reflect")  # numpy "reflect" = scipy.ndimage "mirror"
    resp = np.stack([fftconvolve(padded, k[::-1, ::-1], mode="valid") for k in bank])
    edge = np.abs(resp[:18]).reshape(3, 6, *cell.shape).max(1)
    bar = np.abs(resp[18:36]).reshape(3, 6, *cell.shape).max(1)
    return np.concatenate([resp[36:38], edge, bar])  # Gaussian, LoG, 3 edge, 3 bar


@pytest.fixture(scope="module")
def fitted():
    cells = torch.from_numpy(textured_cells(6, seed=4)).float()[:, None]
    return Textons(n_textons=8, seed=0).fit(cells), cells


class TestMR8Bank:
    def test_bank_properties(self):
        bank = mr8_bank()
        assert bank.shape == (38, 49, 49)
        np.testing.assert_allclose(bank.sum(axis=(1, 2)), 0, atol=1e-12)
        np.testing.assert_allclose(np.abs(bank).sum(axis=(1, 2)), 1, rtol=1e-12)
        flipped = bank[:, ::-1, ::-1]
        # Edge filters are odd up to their (removed) mean, bar filters even.
        np.testing.assert_allclose(flipped[:18] - flipped[:18].mean((1, 2), keepdims=True), -bank[:18], atol=1e-12)
        np.testing.assert_allclose(flipped[18:], bank[18:], atol=1e-12)
        # Orientation 90 deg of scale 1 is orientation 0 rotated by 90 deg.
        np.testing.assert_allclose(np.rot90(bank[18]), bank[21], atol=1e-12)

    def test_edge_filter_hand_made(self):
        # Scale-1 edge at 0 deg: x-derivative of G(3) along x times G(1) across y.
        # Its value at (row 0, col 1) relative to (row 0, col 2) is known in closed form
        # before normalisation; normalisation (minus mean, over L1) keeps differences' ratio.
        b = mr8_bank()[0]
        c = 24
        g = lambda u, s: math.exp(-u * u / (2 * s * s))  # noqa: E731
        d = lambda u, s: -u / (s * s) * g(u, 1)  # noqa: E731  (derivative across, sigma 1)
        # f(y, x) ~ G_3(x) * dG_1(y): along x = column offset, across = row offset
        v = lambda dy, dx: g(dx, 3) * d(dy, 1)  # noqa: E731
        ratio = (b[c + 1, c + 2] - b[c, c + 2]) / (b[c + 1, c] - b[c, c])
        assert ratio == pytest.approx((v(1, 2) - v(0, 2)) / (v(1, 0) - v(0, 0)), rel=1e-9)

    def test_responses_match_scipy(self):
        cells = textured_cells(2, seed=1)
        ours = mr8_responses(torch.from_numpy(cells)[:, None], MR8()).numpy()
        bank = mr8_bank()
        for i, c in enumerate(cells):
            ref = ref_mr8(c, bank)
            assert np.abs(ours[i] - ref).max() / np.abs(ref).max() < 1e-6

    def test_reference_padding_is_ndimage_mirror(self):
        cell = textured_cells(1, seed=3)[0]
        bank = mr8_bank()
        ref = ref_mr8(cell, bank)
        edge0 = np.abs(np.stack([ndi.correlate(cell, k, mode="mirror") for k in bank[:6]])).max(0)
        np.testing.assert_allclose(ref[2], edge0, atol=1e-10)

    def test_direct_equals_fft(self):
        x = torch.from_numpy(textured_cells(1, seed=2)).float()[:, None]
        a, b = mr8_responses(x, MR8(), "fft"), mr8_responses(x, MR8(), "direct")
        assert (a - b).abs().max() / b.abs().max() < 1e-4


class TestTextonDictionary:
    def test_recovers_blob_centres(self):
        g = torch.Generator().manual_seed(0)
        centres = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]])
        x = (centres[:, None] + 0.3 * torch.randn(4, 200, 2, generator=g)).reshape(-1, 2)
        d = TextonDictionary(4, seed=3).fit(x)
        found = d.centers_[torch.cdist(centres, d.centers_).argmin(1)]
        assert (found - centres).abs().max() < 0.1
        # inertia = sum of squared distances to the fitted centres
        ref = torch.cdist(x.double(), d.centers_.double()).min(1).values.pow(2).sum()
        assert d.inertia_ == pytest.approx(ref.item(), rel=1e-4)

    def test_seeded(self):
        x = torch.randn(600, 8, generator=torch.Generator().manual_seed(1))
        a = TextonDictionary(8, seed=5).fit(x).centers_
        b = TextonDictionary(8, seed=5).fit(x).centers_
        c = TextonDictionary(8, seed=6).fit(x).centers_
        assert torch.equal(a, b) and not torch.equal(a, c)

    def test_too_few_samples(self):
        with pytest.raises(ValueError, match="3 samples for 4 textons"):
            TextonDictionary(4).fit(torch.randn(3, 2))


class TestTextons:
    def test_histogram_matches_reference(self, fitted):
        t, _ = fitted
        cells = textured_cells(2, seed=5)
        ours = t(torch.from_numpy(cells)[:, None]).numpy()
        bank, centres = mr8_bank(), t.textons.double().numpy()
        for i, c in enumerate(cells):
            mr = ref_mr8(c, bank).reshape(8, -1).T
            label = np.linalg.norm(mr[:, None] - centres[None], axis=-1).argmin(1)
            ref = np.bincount(label, minlength=8) / label.size
            np.testing.assert_allclose(ours[i], ref, atol=1e-12)
            assert ours[i].sum() == pytest.approx(1.0)

    def test_fit_reproducible_and_seeded(self, fitted):
        t, cells = fitted
        again = Textons(n_textons=8, seed=0).fit(cells)
        other = Textons(n_textons=8, seed=1).fit(cells)
        assert torch.equal(t.textons, again.textons) and not torch.equal(t.textons, other.textons)

    def test_sampling_counts(self, fitted):
        t, cells = fitted
        giant = t.sample_responses(cells)
        assert giant.shape == (6 * 100, 8)
        # without replacement: 100 distinct responses per cell
        assert all(len(torch.unique(giant[i * 100 : (i + 1) * 100, 0])) == 100 for i in range(6))

    def test_state_dict_round_trip(self, fitted):
        t, cells = fitted
        fresh = Textons(n_textons=8)
        assert not fresh.is_fitted
        fresh.load_state_dict(t.state_dict())
        assert fresh.is_fitted and torch.equal(fresh(cells), t(cells))
        assert set(t.state_dict()) == {"textons", "fitted"}

    def test_not_fitted(self):
        with pytest.raises(NotFittedError, match="not fitted; call fit"):
            Textons()(torch.rand(1, 1, 50, 50))

    def test_shape_and_small_cells(self, fitted):
        t, cells = fitted
        assert t(cells).shape == (6, 8) and Textons().out_dim == 32
        with pytest.raises(ValueError, match="smaller than the largest filter support 49x49"):
            t(torch.rand(1, 1, 40, 40))


class TestTextonsKernel:
    """The fused CPU path (MR8 maxima + nearest texton + histogram in one
    pass) against the torch ops it replaces."""

    @staticmethod
    def _torch_path(t, cells):
        from asas_torch.descriptors import mr8_responses, texton_histogram

        return texton_histogram(mr8_responses(cells, t.mr8), t.textons.to(cells.dtype))

    @pytest.mark.parametrize("scales", [(1.0, 2.0, 4.0), (1.0, 2.0)])  # the unrolled 8-D and the generic loop
    def test_equals_torch_ops(self, scales):
        cells = torch.from_numpy(textured_cells(37, seed=9))[:, None]  # float64: no near-ties
        t = Textons(n_textons=6, scales=scales, seed=1).fit(cells[:8])
        with torch.no_grad():
            fused = t(cells)
            ref = self._torch_path(t, cells)
        assert fused.shape == (37, 6) and fused.dtype == torch.float64
        assert torch.equal(fused, ref)

    def test_float32_within_a_pixel_or_two(self, fitted):
        t, cells = fitted
        with torch.no_grad():
            fused, ref = t(cells), self._torch_path(t, cells)
        # float32 distances summed in another order may flip a near-tie pixel.
        assert (fused - ref).abs().max() <= 2.0 / (50 * 50) + 1e-7
        assert torch.allclose(fused.sum(1), torch.ones(len(cells)))


def ref_raw(cell, bank):
    """Every filter's mirror-padded correlation (scipy fftconvolve), ``(K, h, w)``."""
    r = bank.shape[-1] // 2
    padded = np.pad(cell, r, mode="reflect")
    return np.stack([fftconvolve(padded, k[::-1, ::-1], mode="valid") for k in bank])


class TestMirrorPeriod:
    """The fused CPU path's filtering over the mirror period (mirror_fft):
    each transform read at mirrored positions gives the mirrored filters."""

    @staticmethod
    def _responses(cells, mr8):
        from asas_torch.descriptors.mirror_fft import correlate_mirror_packed, mirror_responses

        h, w = cells.shape[-2:]
        bank = mr8.mirror_bank(h, w)
        return mirror_responses(correlate_mirror_packed(cells, bank), bank, h, w).numpy()

    @pytest.mark.parametrize("dtype, tol", [(torch.float32, 1e-6), (torch.float64, 1e-12)])
    @pytest.mark.parametrize("size", [(50, 50), (52, 61)])
    def test_all_filters_match_scipy(self, dtype, tol, size):
        rng = np.random.default_rng(7)
        cells = textured_cells(2, size=max(size), seed=6)[:, : size[0], : size[1]] + 0.05 * rng.random((2, *size))
        mr8 = MR8()
        bank = mr8.mirror_bank(*size)
        assert bank.n_channels == 7 and bank.size == (2 * size[0] - 2, 2 * size[1] - 2)
        ours = self._responses(torch.from_numpy(cells)[:, None].to(dtype), mr8)
        for i, c in enumerate(cells):
            ref = ref_raw(c, mr8.kernels)
            assert ours[i].shape == ref.shape
            assert np.abs(ours[i] - ref).max() / np.abs(ref).max() < tol

    @pytest.mark.parametrize("n_orientations", [4, 5])
    def test_other_orientation_counts(self, n_orientations):
        cell = textured_cells(1, seed=8)
        mr8 = MR8(scales=(1.0, 2.0), n_orientations=n_orientations)
        ours = self._responses(torch.from_numpy(cell)[:, None], mr8)[0]
        ref = ref_raw(cell[0], mr8.kernels)
        assert ours.shape == (2 * 2 * n_orientations + 2, 50, 50)
        assert np.abs(ours - ref).max() / np.abs(ref).max() < 1e-12

    def test_groups_are_checked(self):
        from asas_torch.descriptors.mirror_fft import MirrorBank

        kernels = mr8_bank()
        good = MR8().mirror_groups()
        bad = [(a, b) for a, b in good]
        bad[0] = ([1], [19, 5, 23])  # the bar at 30 deg is no mirror image of the edge
        with pytest.raises(ValueError, match="not in the span"):
            MirrorBank(kernels, bad, (98, 98))
        with pytest.raises(ValueError, match="each of the 38 kernels once"):
            MirrorBank(kernels, good[1:], (98, 98))

    def test_padded_fft_kept_for_large_cells(self):
        mr8 = MR8()
        # 50x50: 7 transforms of 98^2 against 19 of 100^2; 300x300: 7 of 598^2 against 19 of 350^2.
        assert mr8.mirror_bank(50, 50) is not None and mr8.mirror_bank(300, 300) is None

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_fused_paths_agree(self, dtype):
        cells = torch.from_numpy(textured_cells(40, seed=10))[:, None].to(dtype)
        t = Textons(n_textons=8, seed=2).fit(cells[:10].float())
        threads = torch.get_num_threads()
        with torch.no_grad():
            mirror = t(cells)
            try:
                torch.set_num_threads(1)  # the serial kernel
                serial = t(cells)
            finally:
                torch.set_num_threads(threads)
            t.filtering = "padded"
            padded = t(cells)
        assert torch.equal(serial, mirror)
        assert mirror.dtype == dtype and mirror.shape == (40, 8)
        # float32: one pixel may flip at a near-tie; float64: equal.
        assert (mirror - padded).abs().max() <= (0 if dtype == torch.float64 else 1.0 / 2500 + 1e-7)
        assert torch.allclose(mirror.sum(1), torch.ones(40, dtype=dtype))


class TestParityParts:
    """The fused CPU path's filtering by the filters' parity parts
    (mirror_parity): cosine and sine transforms by GEMMs, equal to the
    mirror-border correlation."""

    @staticmethod
    def _responses(cells, bank):
        from asas_torch.descriptors.mirror_parity import parity_components, parity_responses

        return parity_responses(parity_components(cells, bank), bank).numpy()

    @pytest.mark.parametrize("dtype, tol", [(torch.float32, 1e-6), (torch.float64, 1e-12)])
    @pytest.mark.parametrize("size", [(50, 50), (52, 61), (26, 30)])
    def test_all_filters_match_scipy(self, dtype, tol, size):
        rng = np.random.default_rng(3)
        cells = textured_cells(2, size=max(size), seed=5)[:, : size[0], : size[1]] + 0.05 * rng.random((2, *size))
        mr8 = MR8()
        # 38 filters, 38 distinct parts: the filters at a and pi - a share theirs up to sign
        assert mr8.parity_bank(*size).n_components == 38
        ours = self._responses(torch.from_numpy(cells)[:, None].to(dtype), mr8.parity_bank(*size))
        for i, c in enumerate(cells):
            ref = ref_raw(c, mr8.kernels)
            assert ours[i].shape == ref.shape
            assert np.abs(ours[i] - ref).max() / np.abs(ref).max() < tol

    @pytest.mark.parametrize("n_orientations, n_parts", [(4, 18), (5, 22)])
    def test_other_orientation_counts(self, n_orientations, n_parts):
        cell = textured_cells(1, seed=8)
        mr8 = MR8(scales=(1.0, 2.0), n_orientations=n_orientations)
        assert mr8.parity_bank(50, 50).n_components == n_parts
        ours = self._responses(torch.from_numpy(cell)[:, None], mr8.parity_bank(50, 50))[0]
        ref = ref_raw(cell[0], mr8.kernels)
        assert ours.shape == (2 * 2 * n_orientations + 2, 50, 50)
        assert np.abs(ours - ref).max() / np.abs(ref).max() < 1e-12

    def test_parts_hand_made(self):
        from asas_torch.descriptors.mirror_parity import ParityBank

        even = np.zeros((3, 3))
        even[1] = [1.0, 2.0, 1.0]  # even in both: one part
        odd = np.zeros((3, 3))
        odd[1] = [-1.0, 0.0, 1.0]  # even in rows, odd in columns
        kernels = [even, odd, -odd, even + odd]
        bank = ParityBank(np.stack(kernels), 8, 8)
        assert bank.n_components == 2 and [g[0] for g in bank.groups] == [(1, 1), (1, -1)]
        assert bank.parts.tolist() == [[0, 0], [1, 1], [1, 1], [0, 1]]
        assert bank.signs.tolist() == [[1, 0], [1, 0], [-1, 0], [1, 1]]
        cell = np.random.default_rng(0).random((8, 8))
        ours = self._responses(torch.from_numpy(cell)[None, None], bank)[0]
        for k, got in zip(kernels, ours):
            np.testing.assert_allclose(got, ndi.correlate(cell, k, mode="mirror"), atol=1e-12)

    def test_bad_banks_are_refused(self):
        from asas_torch.descriptors.mirror_parity import ParityBank, parity_components

        rng = np.random.default_rng(1)
        with pytest.raises(ValueError, match="kernel 0 has 4 parity parts"):
            ParityBank(rng.random((1, 5, 5)), 20, 20)  # no symmetry: all four parts
        with pytest.raises(ValueError, match="do not fit in the mirror period"):
            ParityBank(mr8_bank(), 20, 20)
        bank = ParityBank(mr8_bank(), 50, 50)
        with pytest.raises(ValueError, match=r"built for \(50, 50\) cells, got 40x50"):
            parity_components(torch.zeros(1, 1, 40, 50), bank)
        with pytest.raises(ValueError, match="work must hold"):
            parity_components(torch.zeros(2, 1, 50, 50), bank, torch.empty(10))

    def test_path_choice(self):
        mr8 = MR8()
        assert mr8.fused_path(50, 50)[0] == "parity" and mr8.fused_path(96, 80)[0] == "parity"
        assert mr8.fused_path(100, 100)[0] == "mirror" and mr8.fused_path(300, 300)[0] == "padded"
        assert mr8.fused_path(50, 50, "mirror")[0] == "mirror" and mr8.fused_path(50, 50, "padded")[0] == "padded"
        assert mr8.fused_path(200, 200, "parity")[0] == "parity"
        assert mr8.fused_path(20, 20)[0] == "padded"  # the kernels do not fit any mirror period
        with pytest.raises(ValueError, match="filtering='fft' is not allowed"):
            mr8.fused_path(50, 50, "fft")

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_fused_paths_agree(self, dtype):
        cells = torch.from_numpy(textured_cells(40, seed=11))[:, None].to(dtype)
        t = Textons(n_textons=8, seed=3).fit(cells[:10].float())
        threads = torch.get_num_threads()
        got = {}
        with torch.no_grad():
            for path in ("parity", "mirror"):
                t.filtering = path
                got[path] = t(cells)
            t.filtering = "parity"
            try:
                torch.set_num_threads(1)  # the serial kernel, one-thread GEMMs
                serial = t(cells)
            finally:
                torch.set_num_threads(threads)
        # float32: one pixel may flip at a near-tie (the GEMMs' blocking may
        # differ with the thread count, and the mirror path sums otherwise); float64: equal.
        tol = 0 if dtype == torch.float64 else 1.0 / 2500 + 1e-7
        assert (serial - got["parity"]).abs().max() <= tol
        assert got["parity"].dtype == dtype and got["parity"].shape == (40, 8)
        assert (got["parity"] - got["mirror"]).abs().max() <= tol
        assert torch.allclose(got["parity"].sum(1), torch.ones(40, dtype=dtype))

    def test_kernel_checks_its_layout(self):
        from asas_torch.kernels import mr8_parity_histograms

        comp = torch.zeros(38, 2, 50, 50)
        with pytest.raises(ValueError, match="mr8_parity_histograms: expected 36 oriented filters"):
            mr8_parity_histograms(comp, np.zeros((30, 2), np.int64), np.zeros((30, 2)), 36, 6, torch.zeros(4, 8))
