"""Archive overlays: the table-lookup overlay of pooled cells, the pooling,
and overlay names (readable, unique per resolved path)."""

import numpy as np
import pytest


def test_overlay_names_are_unique_and_safe():
    from asas_torch.archive.overlays import overlay_name

    keys = ["/v/sol1/a b.png", "/v/sol1/a,b.png", "/v/sol1/a_b.png", "/v/sol1/a\nb.png", "/w/sol1/a b.png"]
    names = [overlay_name(k) for k in keys]
    assert len(set(names)) == len(keys)  # differ only in characters a name cannot keep: still unique
    assert all(n.endswith(".png") and "/" not in n and " " not in n and "," not in n for n in names)
    assert names[0].startswith("v__sol1__a_b-") and overlay_name(keys[0]) == names[0]  # stable


def test_archive_overlay_equals_overlay_cells_on_the_rebuilt_image(tmp_path):
    """The archive's indexed overlay of pooled cells, written as PNG and
    decoded by Pillow, is what overlay_cells gives on the grey image those
    cells rebuild, its grey quantised to the palette's levels."""
    from PIL import Image

    from asas_torch.archive.overlays import overlay_indexed
    from asas_torch.viz.overlay import indexed_palette, overlay_cells, save_overlay_png

    rng = np.random.default_rng(4)
    classes = ["sand", "bedrock", "gravel"]
    sp, cell, row_offset, grid = 5, 10, 40, (3, 4)
    # Cells at (row, col) of the grid; (2, 3) is missing (a partial cell).
    rc = [(r, c) for r in range(3) for c in range(4) if (r, c) != (2, 3)]
    small = rng.integers(0, 256, (len(rc), sp, sp), dtype=np.uint8)
    small[0, 0, :3] = [0, 128, 255]  # the ends of the grey range
    origins = np.array([[row_offset + r * cell, c * cell] for r, c in rc])
    labels = rng.integers(-1, 3, len(rc))
    levels, colours = indexed_palette(classes)
    assert levels == 84
    index = overlay_indexed(small, origins, labels, row_offset, cell, grid, 3, levels)
    with Image.open(save_overlay_png(tmp_path / "o.png", index, colours=colours)) as im:
        assert im.mode == "P"
        got = np.asarray(im.convert("RGB"))
    grey = np.zeros((grid[0] * sp, grid[1] * sp), dtype=np.uint8)
    for (r, c), s in zip(rc, small):
        q = np.rint(np.rint(s * ((levels - 1) / 255.0)) * (255.0 / (levels - 1)))
        grey[r * sp : (r + 1) * sp, c * sp : (c + 1) * sp] = q
    scaled = np.array([[r * sp, c * sp] for r, c in rc])
    np.testing.assert_array_equal(got, overlay_cells(grey, scaled, labels, sp, classes))
    assert (got[2 * sp :, 3 * sp :] == 0).all()  # the missing cell stays black
    # Quantisation moves a grey level by at most half a step (255 / 83 / 2).
    exact = np.zeros_like(grey)
    for (r, c), s in zip(rc, small):
        exact[r * sp : (r + 1) * sp, c * sp : (c + 1) * sp] = s
    assert np.abs(grey.astype(int) - exact).max() <= 2


@pytest.mark.parametrize("size,factor", [(50, 2), (51, 3), (8, 1)])
def test_overlay_cells_are_pooled_means(size, factor):
    import torch

    from asas_torch.archive.overlays import small_cells

    cells = torch.rand(5, 1, size, size, generator=torch.Generator().manual_seed(size)) * 1.4 - 0.2
    x = torch.nn.functional.avg_pool2d(cells, factor) if factor > 1 else cells
    ref = (x[:, 0].clamp(0, 1) * 255).round().to(torch.uint8).numpy()
    got = small_cells(cells, factor)
    assert got.shape == (5, size // factor, size // factor) and got.dtype == np.uint8
    assert np.abs(got.astype(int) - ref).max() <= 1  # float rounding at .5 only
    assert (got == ref).mean() > 0.99
