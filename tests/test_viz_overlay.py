"""The overlay PNG writer: what it writes reads back identically with Pillow."""

import numpy as np
import pytest
from PIL import Image

from asas_torch.viz.overlay import encode_png_rgb, save_overlay_png


@pytest.mark.parametrize("shape", [(150, 250, 3), (7, 3, 3), (1, 1, 3), (13, 17)])
def test_round_trip_through_pillow(tmp_path, shape):
    rgb = np.random.default_rng(sum(shape)).integers(0, 256, shape, dtype=np.uint8)
    path = save_overlay_png(tmp_path / "o.png", rgb)
    with Image.open(path) as im:
        assert im.format == "PNG" and im.mode == ("RGB" if len(shape) == 3 else "L")
        np.testing.assert_array_equal(np.asarray(im), rgb)
    assert not list(tmp_path.glob("*.tmp.png"))  # written atomically


def test_compression_levels_decode_the_same(tmp_path):
    rgb = np.tile(np.arange(256, dtype=np.uint8)[None, :, None], (40, 1, 3))
    sizes = []
    for level in (0, 1, 9):
        data = encode_png_rgb(rgb, level)
        (tmp_path / f"{level}.png").write_bytes(data)
        with Image.open(tmp_path / f"{level}.png") as im:
            np.testing.assert_array_equal(np.asarray(im), rgb)
        sizes.append(len(data))
    assert sizes[0] > sizes[1] >= sizes[2]


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="uint8"):
        encode_png_rgb(np.zeros((4, 4, 3), dtype=np.float32))
    with pytest.raises(ValueError, match=r"\(4, 4, 4\)"):
        encode_png_rgb(np.zeros((4, 4, 4), dtype=np.uint8))


def _blend_reference(grey, label_map, classes, alpha):
    """Plain per-pixel blend: class colour at ``alpha``, unknown (-2) painted
    black outright, no cell (-1) left grey."""
    from asas_torch.viz.colors import class_color

    out = np.empty(grey.shape + (3,), dtype=np.uint8)
    for (i, j), g in np.ndenumerate(grey):
        lab = label_map[i, j]
        if lab == -1:
            out[i, j] = g
        elif lab == -2:
            out[i, j] = class_color("unknown")
        else:
            col = np.asarray(class_color(classes[lab], lab), dtype=np.float64)
            out[i, j] = np.clip(np.rint(g * (1 - alpha) + col * alpha), 0, 255)
    return out


def test_overlay_cells_equals_a_per_pixel_blend():
    from asas_torch.viz.overlay import overlay_cells

    rng = np.random.default_rng(3)
    classes = ["sand", "bedrock", "gravel"]
    grey = rng.integers(0, 256, (23, 31), dtype=np.uint8)
    origins = np.array([[0, 0], [0, 10], [10, 0], [10, 20], [3, 21]])
    labels = np.array([0, 1, 2, -1, 3])  # -1 and 3 (out of range) are unknown
    label_map = np.full(grey.shape, -1)
    for (r, c), l in zip(origins, labels):
        label_map[r : r + 10, c : c + 10] = l if 0 <= l < 3 else -2
    for alpha in (0.45, 0.3):
        got = overlay_cells(grey, origins, labels, 10, classes, alpha=alpha)
        np.testing.assert_array_equal(got, _blend_reference(grey, label_map, classes, alpha))
    # A float image is quantised to 8 bits first.
    got = overlay_cells(grey / 255.0, origins, labels, 10, classes)
    np.testing.assert_array_equal(got, _blend_reference(grey, label_map, classes, 0.45))


def test_archive_overlay_equals_overlay_cells_on_the_rebuilt_image():
    """The archive writer's table lookup on pooled cells (classify.batch)
    gives what overlay_cells gives on the grey image those cells rebuild."""
    from asas_torch.classify.batch import _overlay_rgb
    from asas_torch.viz.overlay import overlay_cells, palette, tint_table

    rng = np.random.default_rng(4)
    classes = ["sand", "bedrock", "gravel"]
    sp, cell, row_offset, grid = 5, 10, 40, (3, 4)
    # Cells at (row, col) of the grid; (2, 3) is missing (a partial cell).
    rc = [(r, c) for r in range(3) for c in range(4) if (r, c) != (2, 3)]
    small = rng.integers(0, 256, (len(rc), sp, sp), dtype=np.uint8)
    origins = np.array([[row_offset + r * cell, c * cell] for r, c in rc])
    labels = rng.integers(-1, 3, len(rc))
    got = _overlay_rgb(small, origins, labels, row_offset, cell, grid, tint_table(palette(classes)).reshape(-1, 3), 3)
    grey = np.zeros((grid[0] * sp, grid[1] * sp), dtype=np.uint8)
    for (r, c), s in zip(rc, small):
        grey[r * sp : (r + 1) * sp, c * sp : (c + 1) * sp] = s
    scaled = np.array([[r * sp, c * sp] for r, c in rc])
    np.testing.assert_array_equal(got, overlay_cells(grey, scaled, labels, sp, classes))
    assert (got[2 * sp :, 3 * sp :] == 0).all()  # the missing cell stays black


@pytest.mark.parametrize("size,factor", [(50, 2), (51, 3), (8, 1)])
def test_overlay_cells_are_pooled_means(size, factor):
    import torch

    from asas_torch.classify.batch import _small_cells

    cells = torch.rand(5, 1, size, size, generator=torch.Generator().manual_seed(size)) * 1.4 - 0.2
    x = torch.nn.functional.avg_pool2d(cells, factor) if factor > 1 else cells
    ref = (x[:, 0].clamp(0, 1) * 255).round().to(torch.uint8).numpy()
    got = _small_cells(cells, factor)
    assert got.shape == (5, size // factor, size // factor) and got.dtype == np.uint8
    assert np.abs(got.astype(int) - ref).max() <= 1  # float rounding at .5 only
    assert (got == ref).mean() > 0.99
