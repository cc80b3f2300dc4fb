"""The k-NN and the terrain library on any device: the same neighbours,
votes and FIFO evictions on CPU and (when present) CUDA, float64 kept.

Each test runs on the CPU always and on CUDA when one is present (skipped,
with the reason, otherwise). On the CPU the search takes the compiled tiled
selection; on CUDA the torch definition (product + topk)."""

import numpy as np
import pytest
import torch

from asas_torch.classify.knn import KNNClassifier, knn_search, loo_neighbors
from asas_torch.classify.library import TerrainLibrary

DEVICES = [
    "cpu",
    pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(),
                                                  reason="no CUDA device on this machine")),
]


def _brute64(q, lib, k):
    d = ((q.double().cpu()[:, None] - lib.double().cpu()[None]) ** 2).sum(2)
    s, i = d.sort(dim=1, stable=True)
    return s[:, :k].sqrt(), i[:, :k]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_search_on_device_equals_float64_brute_force(device, dtype):
    g = torch.Generator().manual_seed(0)
    lib = torch.randn(3000, 16, generator=g, dtype=dtype)
    q = torch.randn(200, 16, generator=g, dtype=dtype)
    d, i = knn_search(q.to(device), lib.to(device), 25)
    assert d.device.type == device and i.device.type == device and d.dtype == dtype
    rd, ri = _brute64(q, lib, 25)
    if dtype == torch.float64:
        assert torch.equal(i.cpu(), ri)
    else:  # float32 near-ties may swap
        assert (i.cpu() == ri).float().mean() > 0.999
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    np.testing.assert_allclose(d.cpu().numpy(), rd.numpy(), rtol=tol, atol=tol)


@pytest.mark.parametrize("device", DEVICES)
def test_classifier_and_loo_on_device_equal_cpu(device):
    g = torch.Generator().manual_seed(1)
    X = torch.randn(900, 8, generator=g)
    y = torch.randint(0, 3, (900,), generator=g)
    q = torch.randn(120, 8, generator=g)
    cpu = KNNClassifier(15).fit(X, y, 3)
    dev = KNNClassifier(15).fit(X.to(device), y.to(device), 3)
    pred, conf = dev.predict_with_confidence(q.to(device))
    assert pred.device.type == device
    ref_pred, ref_conf = cpu.predict_with_confidence(q)
    assert torch.equal(pred.cpu(), ref_pred) and torch.allclose(conf.cpu(), ref_conf)
    assert np.array_equal(dev.predict(q.numpy()), ref_pred.numpy())  # numpy in, numpy out
    groups = torch.arange(900) % 7
    assert torch.equal(loo_neighbors(X.to(device), 5, groups).cpu(), loo_neighbors(X, 5, groups))


@pytest.mark.parametrize("device", DEVICES)
def test_library_to_device_adds_and_evicts_there(device):
    lib = TerrainLibrary(torch.zeros(0, 2), torch.zeros(0, dtype=torch.long), torch.zeros(0), ["a", "b"],
                         capacity=2).to(device)
    lib.add(torch.tensor([[1.0, 0], [2.0, 0], [3.0, 0]]), [0, 0, 1], [0.1, 0.2, 0.3])
    lib.add(torch.tensor([[4.0, 0], [5.0, 0]]), ["a", "a"], [0.4, 0.5])
    for name in ("descriptors", "labels", "intensities", "order", "groups"):
        assert getattr(lib, name).device.type == device, name
    assert sorted(lib.descriptors[lib.labels == 0][:, 0].tolist()) == [4.0, 5.0]  # 1 and 2 evicted
    assert lib.descriptors[lib.labels == 1][:, 0].tolist() == [3.0]
    d, i = knn_search(torch.tensor([[4.2, 0.0]]), lib.descriptors, 2)
    assert lib.descriptors[i[0], 0].tolist() == [4.0, 5.0]


@pytest.mark.parametrize("device", DEVICES)
def test_library_saved_from_device_loads_on_cpu(device, tmp_path):
    g = torch.Generator().manual_seed(2)
    lib = TerrainLibrary(torch.randn(12, 4, generator=g), torch.arange(12) % 3, torch.rand(12, generator=g),
                         ["sand", "bedrock", "gravel"]).to(device)
    back = TerrainLibrary.load(lib.save(tmp_path / "lib.pt"))
    assert back.descriptors.device.type == "cpu" and torch.equal(back.descriptors, lib.descriptors.cpu())
