"""HOG follows its module's device: the registered resize matrices are what it
computes with, on the CPU always and on CUDA when one is present."""

import numpy as np
import pytest
import torch

from asas_torch.descriptors import HOG, hog
from _textures import textured_cells
from test_descriptors_hog import ref_hog

DEVICES = [
    "cpu",
    pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(),
                                                  reason="no CUDA device on this machine")),
]


def cells64(n, seed, size=50):
    return torch.from_numpy(textured_cells(n, size=size, seed=seed))[:, None]


@pytest.mark.parametrize("device", DEVICES)
class TestHOGDevice:
    def test_buffers_are_the_resize_matrices_and_move(self, device):
        from asas_torch.descriptors.filters import resize_matrix

        m = HOG().to(device)
        bufs = dict(m.named_buffers())
        assert set(bufs) == {"resize_rows_1", "resize_rows_2", "resize_cols"}
        assert all(b.device.type == device and b.dtype == torch.float64 for b in bufs.values())
        assert m.state_dict() == {}  # they follow from the options; checkpoints stay as they were
        np.testing.assert_array_equal(bufs["resize_rows_2"].cpu().numpy(), resize_matrix(50, 12))
        cols = np.concatenate([resize_matrix(50, k) for k in (25, 12)]).T
        np.testing.assert_array_equal(bufs["resize_cols"].cpu().numpy(), cols)

    def test_float64_parity(self, device):
        x = cells64(4, seed=1)
        cpu = HOG()(x)  # on the CPU: the fused kernel
        out = HOG().to(device)(x.to(device))
        assert out.device.type == device and out.dtype == torch.float64
        torch.testing.assert_close(out.cpu(), cpu, rtol=1e-9, atol=1e-12)
        for i, c in enumerate(x[:, 0].numpy()):
            ref = ref_hog(c)
            assert np.abs(out[i].cpu().numpy() / out[i].sum().item() - ref / ref.sum()).max() < 1e-4 * np.abs(
                ref / ref.sum()).max()

    def test_float32_matches_cpu_kernel(self, device):
        x = cells64(6, seed=2).float()
        m = HOG(ri="none")
        torch.testing.assert_close(m.to(device)(x.to(device)).cpu(), HOG(ri="none")(x), rtol=1e-4, atol=1e-6)

    def test_computes_with_its_buffers(self, device):
        x = cells64(3, seed=3).to(device)
        m = HOG(ri="none").to(device)
        before = m(x)
        with torch.no_grad():
            m.resize_rows_2.zero_()  # the 12x12 scale becomes a constant (zero) image
        after = m(x)
        assert after[:, 16:24].abs().max().item() == 0
        assert before[:, 16:24].abs().sum().item() > 0
        torch.testing.assert_close(after[:, :16], before[:, :16], rtol=0, atol=0)
        torch.testing.assert_close(after[:, 24:], before[:, 24:], rtol=0, atol=0)

    def test_other_cell_size_and_function(self, device):
        x = cells64(3, seed=4, size=40)
        want = HOG()(x)
        torch.testing.assert_close(HOG().to(device)(x.to(device)).cpu(), want, rtol=1e-9, atol=1e-12)
        torch.testing.assert_close(hog(x.to(device)).cpu(), want, rtol=1e-9, atol=1e-12)

    def test_gradient_on_device(self, device):
        x = cells64(2, seed=5).to(device).requires_grad_(True)
        d = HOG(ri="none").to(device)(x)
        d.sum().backward()
        assert x.grad.shape == x.shape and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
        torch.testing.assert_close(d.detach().cpu(), HOG(ri="none")(x.detach().cpu()), rtol=1e-9, atol=1e-12)


def test_bad_cell_size():
    with pytest.raises(ValueError, match="cell_size: expected an integer of at least 12"):
        HOG(cell_size=10)
    with pytest.raises(ValueError, match="cell_size: expected an integer of at least 18"):
        HOG(scales=(1, 2, 4, 6), cell_size=17)
    with pytest.raises(ValueError, match="cell_size"):
        HOG(cell_size=50.0)
