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
