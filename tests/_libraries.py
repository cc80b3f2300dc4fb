"""A small terrain library shared by the pipeline tests."""

import numpy as np
import torch

CLASSES = ["sand", "bedrock", "gravel"]


def small_library(cfg):
    """A library of pure synthetic texture cells with the config's descriptor
    (20 cells of 50x50 per class)."""
    from asas_torch.classify.library import TerrainLibrary
    from asas_torch.data.synthetic import render_class
    from asas_torch.descriptors.registry import build_descriptor, describe

    rng = np.random.default_rng(0)
    cells, labels = [], []
    for k, name in enumerate(CLASSES):
        tex = np.clip(render_class(name, rng, 200, 250), 0, 1).astype(np.float32)
        cells += [tex[r:r + 50, c:c + 50] for r in range(0, 200, 50) for c in range(0, 250, 50)]
        labels += [k] * 20
    cells = torch.from_numpy(np.stack(cells))[:, None]
    d = describe(build_descriptor(cfg.descriptor), cells)
    return TerrainLibrary(d, torch.tensor(labels), cells.mean(dim=(1, 2, 3)), CLASSES,
                          descriptor_config=cfg.descriptor, reference_mean=float(cells.mean()))
