"""The archive on Dask: the same rows as the local path, and a worker killed
mid-run loses nothing and counts nothing twice (LocalCluster, 2 workers)."""

import os
import shutil
import signal
import threading
import time

import pytest

if os.environ.get("CI"):
    import distributed  # CI installs the Dask extra (README): these tests never skip there
else:
    distributed = pytest.importorskip("distributed")

from _libraries import small_library  # noqa: E402
from asas_torch.archive import classify_archive  # noqa: E402
from asas_torch.archive.dask_runner import parse_dask_spec  # noqa: E402
from asas_torch.archive.writers import part_files, read_cells  # noqa: E402
from asas_torch.config import Config  # noqa: E402


@pytest.fixture(scope="module")
def client():
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                       dashboard_address=":0")
    c = distributed.Client(cluster)
    yield c
    c.close()
    cluster.close()


@pytest.fixture(scope="module")
def library():
    return small_library(Config())


@pytest.fixture(scope="module")
def archive(tmp_path_factory):
    """48 synthetic 400x400 scenes (8 distinct, copied)."""
    from asas_torch.data.synthetic import make_synthetic_archive

    root = tmp_path_factory.mktemp("dask_archive")
    pairs = make_synthetic_archive(root / "src", 8, seed=11, size=(400, 400))
    imgs = root / "images"
    imgs.mkdir()
    for i in range(48):
        shutil.copyfile(pairs[i % 8][0], imgs / f"frame_{i:03d}.png")
    return imgs


def _rows(out):
    t = read_cells(out).to_pandas()
    return sorted(map(tuple, t[["image", "row", "col", "label", "confidence"]].astype(str).values.tolist()))


def test_dask_gives_the_local_rows(client, library, archive, tmp_path):
    local = classify_archive(archive, library, tmp_path / "local", progress=False)
    dask = classify_archive(archive, library, tmp_path / "dask", client=client, partition_size=6, progress=False)
    assert dask.engine == "dask" and dask.partitions == 8
    assert (dask.images, dask.cells) == (local.images, local.cells) == (48, 48 * 32)
    assert _rows(tmp_path / "dask") == _rows(tmp_path / "local")
    assert len(list((tmp_path / "dask" / "overlays").glob("*.png"))) == 48


def test_a_killed_worker_loses_nothing_and_counts_nothing_twice(client, library, archive, tmp_path):
    out = tmp_path / "killed"
    result = {}

    def run():
        result["summary"] = classify_archive(archive, library, out, client=client, partition_size=2, progress=False)

    thread = threading.Thread(target=run)
    thread.start()
    deadline = time.monotonic() + 120
    while not part_files(out) and time.monotonic() < deadline:
        time.sleep(0.005)
    pids = client.run(os.getpid)
    victim = sorted(pids.values())[0]
    os.kill(victim, signal.SIGKILL)
    parts_at_kill = len(part_files(out))
    thread.join(timeout=300)
    assert not thread.is_alive()
    assert 1 <= parts_at_kill < 24  # killed mid-run
    s = result["summary"]
    assert (s.images, s.cells, s.run_images, len(s.skipped)) == (48, 48 * 32, 48, 0)
    t = read_cells(out).to_pandas()
    per_image = t.groupby("image").size()
    assert len(per_image) == 48 and (per_image == 32).all()  # every image exactly once
    assert not t.duplicated(["image", "row", "col"]).any()
    assert len(part_files(out)) == 24


def test_cli_dask_local(library, archive, tmp_path):
    from asas_torch.cli import main

    lib = library.save(tmp_path / "lib.pt")
    few = tmp_path / "few"
    few.mkdir()
    for p in sorted(archive.glob("*.png"))[:4]:
        shutil.copyfile(p, few / p.name)
    assert main(["classify", str(few), "--library", str(lib), "--out", str(tmp_path / "o"), "--dask", "local:1",
                 "--no-overlays"]) == 0
    assert len(read_cells(tmp_path / "o")) == 4 * 32


def test_dask_spec():
    assert parse_dask_spec("local:3") == ("local", 3)
    assert parse_dask_spec("tcp://10.0.0.5:8786") == ("address", "tcp://10.0.0.5:8786")
    assert parse_dask_spec("local")[0] == "local"
    for bad in ("lokal", "local:x", "10.0.0.5:8786", ""):
        with pytest.raises(ValueError, match="expected local, local:N or a scheduler address"):
            parse_dask_spec(bad)
