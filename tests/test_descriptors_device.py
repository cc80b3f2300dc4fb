"""GIST and Textons follow their input's device, and float64 stays float64.

Devices: ``cpu`` (the fused Numba kernels), ``cpu-torch`` (cells that
require grad, so the torch ops every other device runs are taken on the
CPU) and ``cuda`` (skipped with its reason when no GPU is present). Each is
checked against the CPU result and against the scipy references of the
descriptor tests.
"""

import numpy as np
import pytest
import torch

from asas_torch.descriptors import GIST, Textons
from asas_torch.descriptors.filters import mr8_bank
from _textures import textured_cells
from test_descriptors_gist import ref_gist
from test_descriptors_textons import ref_mr8

DEVICES = [
    "cpu",
    "cpu-torch",
    pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(),
                                                  reason="no CUDA device: torch.cuda.is_available() is False")),
]


def put(t: torch.Tensor, device: str) -> torch.Tensor:
    """``t`` on the device; for ``cpu-torch`` a leaf that requires grad."""
    if device == "cpu-torch":
        return t.clone().requires_grad_(True)
    return t.to(device)


def dev(device: str) -> torch.device:
    return torch.device("cpu" if device == "cpu-torch" else device)


@pytest.fixture(scope="module")
def cells64():
    return torch.from_numpy(textured_cells(3, seed=11))[:, None]  # float64


@pytest.fixture(scope="module")
def textons(cells64):
    return Textons(n_textons=8, seed=2).fit(cells64.float())


@pytest.mark.parametrize("device", DEVICES)
class TestGISTDevice:
    def test_follows_device_and_matches_cpu(self, device, cells64):
        x = cells64.float()
        cpu = GIST()(x)
        m = GIST().to(dev(device))
        out = m(put(x, device))
        assert out.device == dev(device) and out.dtype == torch.float32 and out.shape == (3, 24)
        torch.testing.assert_close(out.detach().cpu(), cpu, rtol=1e-5, atol=1e-7)

    @pytest.mark.parametrize("conv", ["auto", "direct", "fft", "separable"])
    def test_float64_parity(self, device, cells64, conv):
        m = GIST(conv=conv).to(dev(device))
        d64 = m(put(cells64, device)).detach().cpu()
        d32 = m(put(cells64.float(), device)).detach().cpu()
        assert d64.dtype == torch.float64 and d32.dtype == torch.float32
        torch.testing.assert_close(d32.double(), d64, rtol=1e-5, atol=1e-7)
        for i, c in enumerate(cells64[:, 0].numpy()):  # float64 equals scipy.ndimage to rounding
            np.testing.assert_allclose(d64[i].numpy(), ref_gist(c), rtol=1e-10)

    def test_describe_image(self, device):
        img = torch.from_numpy(textured_cells(1, size=120, seed=12))[:, None][..., :100, :]
        cpu = GIST().describe_image(img, 50)
        out = GIST().to(dev(device)).describe_image(put(img, device), 50)
        assert out.device == dev(device) and out.shape == (1, 2, 2, 24)
        torch.testing.assert_close(out.detach().cpu(), cpu, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("device", DEVICES)
class TestTextonsDevice:
    def test_follows_device_and_matches_reference(self, device, textons, cells64):
        t = Textons(n_textons=8)
        t.load_state_dict(textons.state_dict())
        t.to(dev(device))
        assert t.textons.device == dev(device)
        out = t(put(cells64, device))
        assert out.device == dev(device) and out.dtype == torch.float64
        centres = textons.textons.double().numpy()
        for i, c in enumerate(cells64[:, 0].numpy()):  # float64: the exact histogram of the scipy responses
            mr = ref_mr8(c, mr8_bank()).reshape(8, -1).T
            label = np.linalg.norm(mr[:, None] - centres[None], axis=-1).argmin(1)
            np.testing.assert_allclose(out[i].detach().cpu().numpy(), np.bincount(label, minlength=8) / label.size,
                                       atol=1e-12)
        out32 = t(put(cells64.float(), device)).detach().cpu()
        assert out32.dtype == torch.float32
        # float32 distances may flip a near-tie pixel or two
        assert (out32.double() - out.detach().cpu()).abs().max() <= 2.0 / 2500 + 1e-7

    def test_fit_on_device(self, device, textons, cells64):
        t = Textons(n_textons=8, seed=2).to(dev(device)).fit(cells64.float().to(dev(device)))
        assert t.textons.device == dev(device) and t.is_fitted
        # the same sampled pixels and k-means from the same seed; responses
        # differ between devices only by rounding
        torch.testing.assert_close(t.textons.cpu(), textons.textons, rtol=1e-4, atol=1e-6)

    def test_describe_image(self, device, textons):
        img = torch.from_numpy(textured_cells(1, size=110, seed=13))[:, None][..., :100, :]
        cpu = Textons(n_textons=8)
        cpu.load_state_dict(textons.state_dict())
        ref = cpu.describe_image(img, 50)
        out = cpu.to(dev(device)).describe_image(put(img, device), 50)
        assert out.device == dev(device) and out.shape == (1, 2, 2, 8)
        torch.testing.assert_close(out.detach().cpu(), ref, rtol=0, atol=1e-12)
