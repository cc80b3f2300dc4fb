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


def test_risk_and_terrain_palettes_share_no_colour():
    """The report draws terrain and risk side by side: each risk colour is
    far (RGB distance > 100) from every terrain colour, unknown and the
    colours of classes added at run time included."""
    from asas_torch.viz.colors import CLASS_COLORS, EXTRA_COLORS, RISK_COLORS

    terrain = [np.array(c, float) for c in list(CLASS_COLORS.values()) + EXTRA_COLORS]
    for level, colour in RISK_COLORS.items():
        if level == "no data":
            continue
        d = min(np.linalg.norm(np.array(colour, float) - t) for t in terrain)
        assert d > 100, (level, colour, d)
    levels = [np.array(RISK_COLORS[k], float) for k in ("low", "medium", "high")]
    assert min(np.linalg.norm(a - b) for i, a in enumerate(levels) for b in levels[i + 1:]) > 100
