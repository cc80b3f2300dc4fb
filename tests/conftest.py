"""Shared pytest fixtures (session-scoped, so each is built once per run)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def synthetic_cells_dir(tmp_path_factory) -> Path:
    """A small synthetic ImageFolder (``<root>/<class>/*.png`` + manifest.csv):
    40 pure 50x50 cells per class (sand, bedrock, gravel) from several scenes."""
    from asas_torch.data.synthetic import make_synthetic_cells

    return make_synthetic_cells(tmp_path_factory.mktemp("synthetic_cells"), n_per_class=40, seed=0)


@pytest.fixture(scope="session")
def synthetic_scene():
    """``(image, mask)``: a 500x500 synthetic scene (seed 0), float32 image in
    [0, 1] and uint8 mask (0 sand, 1 bedrock, 2 gravel)."""
    from asas_torch.data.synthetic import generate_scene

    return generate_scene(seed=0, height=500, width=500)


@pytest.fixture(scope="session")
def mars_root() -> Path:
    """The real Mars development set (``../shared/data/mars`` beside the
    project); the test is skipped when it is absent."""
    root = Path(__file__).resolve().parents[2] / "shared" / "data" / "mars"
    if not (root / "cells").is_dir():
        pytest.skip(f"real Mars data not found at {root}")
    return root


@pytest.fixture(scope="session")
def pds_root() -> Path:
    """The real PDS rover products (``../shared/data/pds`` beside the
    project; read-only: copy before writing); skipped when absent."""
    root = Path(__file__).resolve().parents[2] / "shared" / "data" / "pds"
    if not root.is_dir():
        pytest.skip(f"real PDS products not found at {root}")
    return root


@pytest.fixture(scope="session")
def load_script():
    """``load_script(name)``: the module ``scripts/<name>.py``, loaded once
    (``scripts/`` goes on ``sys.path`` for the script's own imports)."""
    scripts = Path(__file__).resolve().parents[1] / "scripts"
    loaded = {}

    def load(name: str):
        if name not in loaded:
            if str(scripts) not in sys.path:
                sys.path.insert(0, str(scripts))
            spec = importlib.util.spec_from_file_location(name, scripts / f"{name}.py")
            mod = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(mod)
            loaded[name] = mod
        return loaded[name]

    return load
