"""TerrainLibrary: FIFO eviction, save/load, config refusal, and the
classifier's re-learning when the library changes."""

import pytest
import torch

from asas_torch.classify.classifier import TerrainClassifier
from asas_torch.classify.library import LibraryError, TerrainLibrary

CLASSES = ["sand", "bedrock", "gravel"]


def _lib(capacity=0):
    g = torch.Generator().manual_seed(0)
    d = torch.randn(30, 32, generator=g)
    y = torch.arange(30) % 3
    it = torch.rand(30, generator=g)
    cfg = {"name": "hog", "ri": "local", "normalize": "none"}
    return TerrainLibrary(d, y, it, CLASSES, descriptor_config=cfg, reference_mean=0.45,
                          provenance={"manifest_sha256": "abc"}, capacity=capacity)


def test_fifo_evicts_oldest_per_class():
    lib = TerrainLibrary(torch.zeros(0, 2), torch.zeros(0, dtype=torch.long), torch.zeros(0), ["a", "b"], capacity=2)
    lib.add(torch.tensor([[1.0, 0], [2.0, 0], [3.0, 0]]), [0, 0, 1], [0.1, 0.2, 0.3])
    v = lib.version
    lib.add(torch.tensor([[4.0, 0], [5.0, 0]]), ["a", "a"], [0.4, 0.5])
    assert lib.version == v + 1
    a = lib.descriptors[lib.labels == 0][:, 0].tolist()
    assert sorted(a) == [4.0, 5.0]  # 1 and 2 (the oldest) evicted
    assert lib.descriptors[lib.labels == 1][:, 0].tolist() == [3.0]  # other class untouched
    lib.add(torch.tensor([[6.0, 0]]), [0], [0.6])
    assert sorted(lib.descriptors[lib.labels == 0][:, 0].tolist()) == [5.0, 6.0]
    lib.set_capacity(1)
    assert lib.descriptors[lib.labels == 0][:, 0].tolist() == [6.0]


def test_save_load_round_trip_gives_identical_predictions(tmp_path):
    lib = _lib(capacity=20)
    path = lib.save(tmp_path / "lib.pt")
    back = TerrainLibrary.load(path)
    for name in ("descriptors", "labels", "intensities", "order", "groups"):
        assert torch.equal(getattr(lib, name), getattr(back, name))
    assert back.classes == CLASSES and back.reference_mean == 0.45 and back.capacity == 20
    assert back.provenance["manifest_sha256"] == "abc"
    q = torch.randn(50, 32, generator=torch.Generator().manual_seed(1))
    qi = torch.rand(50, generator=torch.Generator().manual_seed(2))
    a = TerrainClassifier(lib, k=5).predict(q, qi)
    b = TerrainClassifier(back, k=5).predict(q, qi)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def test_load_refuses_other_descriptor_config_and_bad_files(tmp_path):
    path = _lib().save(tmp_path / "lib.pt")
    TerrainLibrary.load(path, descriptor_config={"name": "hog", "ri": "local", "normalize": "none"})
    with pytest.raises(LibraryError, match="another descriptor config.*ri"):
        TerrainLibrary.load(path, descriptor_config={"name": "hog", "ri": "global"})
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"garbage")
    with pytest.raises(LibraryError, match="not a readable library"):
        TerrainLibrary.load(bad)
    torch.save({"format": "asas-terrain-library", "format_version": 99}, tmp_path / "v99.pt")
    with pytest.raises(LibraryError, match="format_version 99"):
        TerrainLibrary.load(tmp_path / "v99.pt")
    with pytest.raises(LibraryError, match="not found"):
        TerrainLibrary.load(tmp_path / "missing.pt")


def test_bad_library_input():
    with pytest.raises(ValueError, match=r"labels must lie in \[0, 3\)"):
        TerrainLibrary(torch.zeros(2, 4), torch.tensor([0, 3]), torch.zeros(2), CLASSES)
    with pytest.raises(ValueError, match="2 descriptors but 1 labels"):
        TerrainLibrary(torch.zeros(2, 4), torch.tensor([0]), torch.zeros(2), CLASSES)


def test_adaptive_threshold_follows_the_fifo_library():
    # 1-D descriptors: gravel (2) around 0, bedrock (1) around 1, so texture
    # is ambiguous for descriptors near 0; intensities separate them.
    d = torch.tensor([[0.0], [0.1], [0.2], [0.05], [0.15], [0.12]])
    y = torch.tensor([2, 2, 2, 1, 1, 1])
    inten = torch.tensor([0.30, 0.35, 0.40, 0.60, 0.65, 0.70])
    lib = TerrainLibrary(d, y, inten, CLASSES, capacity=3)
    clf = TerrainClassifier(lib, k=3, intensity_thresholding="adaptive", adaptive_rule="youden",
                            it_rules=[("gravel", "bedrock", None)])
    t1 = clf.thresholds["gravel->bedrock"]
    assert t1 == pytest.approx(0.5)
    # A darker bedrock site arrives: the FIFO drops the bright bedrock cells.
    lib.add(torch.tensor([[0.1], [0.11], [0.13]]), [1, 1, 1], [0.45, 0.47, 0.50])
    t2 = clf.thresholds["gravel->bedrock"]
    assert t2 == pytest.approx(0.425)
    pred, _ = clf.predict(torch.tensor([[0.1]]), torch.tensor([0.44]))
    assert pred.tolist() == [1]  # IT now relabels a 0.44 cell; with t1 it stayed gravel


def test_fixed_thresholding_in_classifier():
    d = torch.tensor([[0.0], [0.1], [1.0]])
    lib = TerrainLibrary(d, torch.tensor([2, 2, 1]), torch.tensor([0.3, 0.3, 0.8]), CLASSES)
    clf = TerrainClassifier(lib, k=1, intensity_thresholding="fixed", it_rules=[("gravel", "bedrock", 0.5)])
    assert clf.predict(torch.tensor([[0.05], [0.05]]), torch.tensor([0.4, 0.6]))[0].tolist() == [2, 1]
    none = TerrainClassifier(lib, k=1, intensity_thresholding="none")
    assert none.predict(torch.tensor([[0.05]]))[0].tolist() == [2]


def test_fifo_steady_state_equals_a_reference_fifo():
    """Many adds of random sizes and classes into a full library (some
    batches overfill a class on their own): each class always holds exactly
    its newest ``capacity`` cells, with their own intensities and groups,
    and the rows stay in insertion order (newest last)."""
    from collections import deque

    rng = torch.Generator().manual_seed(3)
    cap = 5
    lib = TerrainLibrary(torch.zeros(0, 3), torch.zeros(0, dtype=torch.long), torch.zeros(0), CLASSES, capacity=cap)
    ref = {c: deque(maxlen=cap) for c in range(3)}
    next_id = 0
    for step in range(60):
        b = int(torch.randint(1, 9, (1,), generator=rng))
        y = torch.randint(0, 3, (b,), generator=rng)
        ids = torch.arange(next_id, next_id + b, dtype=torch.float32)
        next_id += b
        d = torch.stack([ids, ids * 2, -ids], 1)  # the cell's id in every column
        lib.add(d, y, ids / 1000, groups=ids.long() % 4)
        for c, i in zip(y.tolist(), ids.tolist()):
            ref[c].append(i)
        for c in range(3):
            mine = lib.labels == c
            held = lib.descriptors[mine]
            assert sorted(held[:, 0].tolist()) == sorted(ref[c]), (step, c)
            assert torch.equal(held[:, 1], held[:, 0] * 2) and torch.equal(held[:, 2], -held[:, 0])
            assert torch.allclose(lib.intensities[mine], held[:, 0] / 1000)
            assert torch.equal(lib.groups[mine], held[:, 0].long() % 4)
            assert torch.equal(lib.order[mine], held[:, 0].long())  # ids are the insertion order
        assert bool((lib.order[1:] > lib.order[:-1]).all())
    assert len(lib) == 3 * cap


def test_fifo_with_rows_out_of_insertion_order():
    """A library whose rows are not in insertion order (order set by hand)
    still evicts each class's oldest (the general path)."""
    d = torch.arange(6, dtype=torch.float32).unsqueeze(1)
    lib = TerrainLibrary(d, torch.tensor([0, 0, 0, 1, 1, 1]), torch.zeros(6), ["a", "b"], capacity=3)
    lib.order = torch.tensor([5, 1, 3, 0, 4, 2])  # class a oldest: row 1; class b oldest: row 3
    lib._next = 6
    lib.add(torch.tensor([[10.0], [11.0]]), [0, 1], [0.0, 0.0])
    assert sorted(lib.descriptors[lib.labels == 0][:, 0].tolist()) == [0.0, 2.0, 10.0]
    assert sorted(lib.descriptors[lib.labels == 1][:, 0].tolist()) == [4.0, 5.0, 11.0]


def test_classifier_fitted_before_an_add_is_unchanged():
    from asas_torch.classify.knn import KNNClassifier

    lib = _lib(capacity=10)  # 10 cells per class: full
    clf = KNNClassifier(3).fit(lib.descriptors, lib.labels, 3)
    q = torch.randn(20, 32, generator=torch.Generator().manual_seed(4))
    before = clf.kneighbors(q)
    lib.add(torch.randn(6, 32), torch.tensor([0, 1, 2, 0, 1, 2]), torch.rand(6))  # evicts 6 rows
    after = clf.kneighbors(q)
    assert torch.equal(before[0], after[0]) and torch.equal(before[1], after[1])


def _old_format_file(tmp_path, mode):
    """A library as written before issue 13 removed dense mode: its
    descriptor config carries ``mode`` (set after construction, as the old
    code stored it)."""
    lib = _lib()
    lib.descriptor_config = {**lib.descriptor_config, "mode": mode}
    return lib, lib.save(tmp_path / f"old_{mode}.pt")


def test_old_library_with_cell_mode_loads_and_predicts_the_same(tmp_path):
    from asas_torch.classify.classifier import descriptor_for

    lib, path = _old_format_file(tmp_path, "cell")
    assert torch.load(path, weights_only=False)["descriptor_config"]["mode"] == "cell"
    back = TerrainLibrary.load(path, descriptor_config={"name": "hog", "ri": "local", "normalize": "none"})
    assert "mode" not in back.descriptor_config
    assert back.descriptor_config == {"name": "hog", "ri": "local", "normalize": "none"}
    q = torch.randn(40, 32, generator=torch.Generator().manual_seed(3))
    qi = torch.rand(40, generator=torch.Generator().manual_seed(4))
    a, b = TerrainClassifier(_lib(), k=5).predict(q, qi), TerrainClassifier(back, k=5).predict(q, qi)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    cells = torch.rand(3, 1, 50, 50, generator=torch.Generator().manual_seed(5))
    assert torch.equal(descriptor_for(back)(cells), descriptor_for(_lib())(cells))


def test_old_library_with_dense_mode_is_refused_naming_the_field(tmp_path):
    _, path = _old_format_file(tmp_path, "dense")
    with pytest.raises(LibraryError, match=r"old_dense\.pt: descriptor_config\.mode='dense'.*removed.*rebuild"):
        TerrainLibrary.load(path)
    with pytest.raises(LibraryError, match=r"descriptor_config\.mode='dense'"):
        TerrainLibrary(torch.zeros(1, 2), [0], [0.5], ["a"], descriptor_config={"name": "gist", "mode": "dense"})


def test_version_2_library_without_hog_mirror_is_described_without_it(tmp_path, monkeypatch):
    """Libraries written before issue 12 (format_version 2) were built
    without mirror symmetry: a stored config that lacks ``hog_mirror`` reads
    as False there, and as today's default (True) from version 3 on."""
    import dataclasses

    import asas_torch.classify.library as library_module
    from asas_torch.classify.classifier import descriptor_for
    from asas_torch.config import DescriptorConfig

    old = dataclasses.asdict(DescriptorConfig(scales=[1.0, 2.0, 4.0, 6.0]))
    del old["hog_mirror"]  # the full config as build() stored it before the field existed
    lib = TerrainLibrary(torch.zeros(3, 32), [0, 1, 2], [0.2, 0.5, 0.8], CLASSES, descriptor_config=old)
    assert "hog_mirror" not in lib.descriptor_config  # in memory: the default, as any partial config
    monkeypatch.setattr(library_module, "FORMAT_VERSION", 2)
    v2 = lib.save(tmp_path / "v2.pt")
    monkeypatch.undo()
    v3 = lib.save(tmp_path / "v3.pt")
    back2, back3 = TerrainLibrary.load(v2), TerrainLibrary.load(v3)
    assert back2.descriptor_config["hog_mirror"] is False and "hog_mirror" not in back3.descriptor_config
    assert descriptor_for(back2).mirror is False and descriptor_for(back3).mirror is True
    cells = torch.rand(2, 1, 50, 50, generator=torch.Generator().manual_seed(6))
    assert not torch.allclose(descriptor_for(back2)(cells), descriptor_for(back3)(cells))
    # asked for today's defaults (mirror on), the version-2 library is refused naming the field
    with pytest.raises(LibraryError, match="another descriptor config.*hog_mirror: False vs True"):
        TerrainLibrary.load(v2, descriptor_config={**old, "hog_mirror": True})


@pytest.mark.parametrize("name", ["hog", "gist", "textons"])
def test_shipped_libraries_load_with_the_default_config(name):
    import dataclasses
    from pathlib import Path

    from asas_torch.classify.classifier import descriptor_for
    from asas_torch.config import DescriptorConfig

    path = Path(__file__).resolve().parents[1] / "checkpoints" / f"{name}.pt"
    raw = torch.load(path, weights_only=False)
    if raw["format_version"] < 3:
        # textons.pt predates the removal of dense mode and is not re-saved (checksums)
        assert raw["descriptor_config"]["mode"] == "cell"
    lib = TerrainLibrary.load(path)
    assert "mode" not in lib.descriptor_config
    # built with today's defaults (hog.pt and gist.pt were rebuilt for issue 12's sigmas and mirror
    # symmetry), so a run with the default config accepts them
    TerrainLibrary.load(path, descriptor_config=dataclasses.asdict(DescriptorConfig(name=name)))
    cells = torch.rand(2, 1, 50, 50, generator=torch.Generator().manual_seed(6))
    assert descriptor_for(lib)(cells).shape == (2, lib.dim)
