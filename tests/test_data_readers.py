"""Readers: PNG / JPEG / TIFF through PIL, PDS3 .IMG (written here with a
minimal label) through pdr, and the error messages for bad files."""

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from asas_torch.config import ReadConfig
from asas_torch.data.readers import IMAGE_SUFFIXES, ImageReadError, read_image, read_product, to_grayscale_float

BITS = ReadConfig(pds_scaling="bits")


def write_pds3(path: Path, data: np.ndarray, bit_mask: int | None = None, detached: bool = False) -> Path:
    """Write a PDS3 image with a minimal label; ``data`` is (H, W) or
    (bands, H, W), uint8 or uint16 (stored MSB first). Returns the path to
    hand to the reader (the .IMG)."""
    data = np.asarray(data)
    bands, h, w = (1, *data.shape) if data.ndim == 2 else data.shape
    nbytes = data.dtype.itemsize
    bits = 8 * nbytes
    stype = "UNSIGNED_INTEGER" if nbytes == 1 else "MSB_UNSIGNED_INTEGER"
    record = w * nbytes
    raw = data.astype(">u2" if nbytes == 2 else "u1").tobytes()

    def label(pointer: str, label_records: int | None) -> str:
        lines = ["PDS_VERSION_ID = PDS3", "RECORD_TYPE = FIXED_LENGTH", f"RECORD_BYTES = {record}"]
        if label_records is not None:
            lines.append(f"LABEL_RECORDS = {label_records}")
        lines += [
            f"^IMAGE = {pointer}",
            "OBJECT = IMAGE",
            f"  LINES = {h}",
            f"  LINE_SAMPLES = {w}",
            f"  SAMPLE_TYPE = {stype}",
            f"  SAMPLE_BITS = {bits}",
            *([f"  SAMPLE_BIT_MASK = 2#{bit_mask:0{bits}b}#"] if bit_mask else []),
            f"  BANDS = {bands}",
            "  BAND_STORAGE_TYPE = BAND_SEQUENTIAL",
            "END_OBJECT = IMAGE",
            "END",
        ]
        return "\r\n".join(lines) + "\r\n"

    if detached:
        path.write_bytes(raw)
        path.with_suffix(".LBL").write_text(label(f'"{path.name}"', None))
        return path
    for n in range(1, 1000):
        text = label(str(n + 1), n).encode()
        if len(text) <= n * record:
            break
    path.write_bytes(text.ljust(n * record, b" ") + raw)
    return path


def write_pds4(path: Path, data: np.ndarray) -> Path:
    """Write an 8-bit image as ``<stem>.img`` with a minimal PDS4 label ``path`` (.xml)."""
    h, w = data.shape
    data_file = path.with_suffix(".img")
    data_file.write_bytes(data.astype(np.uint8).tobytes())
    path.write_text(
        f"""<?xml version="1.0" encoding="UTF-8"?>
<Product_Observational xmlns="http://pds.nasa.gov/pds4/pds/v1">
  <Identification_Area>
    <logical_identifier>urn:nasa:pds:asas_test:data:{path.stem}</logical_identifier>
    <version_id>1.0</version_id>
    <title>test image</title>
    <information_model_version>1.15.0.0</information_model_version>
    <product_class>Product_Observational</product_class>
  </Identification_Area>
  <File_Area_Observational>
    <File><file_name>{data_file.name}</file_name></File>
    <Array_2D_Image>
      <local_identifier>IMAGE</local_identifier>
      <offset unit="byte">0</offset>
      <axes>2</axes>
      <axis_index_order>Last Index Fastest</axis_index_order>
      <Element_Array><data_type>UnsignedByte</data_type></Element_Array>
      <Axis_Array><axis_name>Line</axis_name><elements>{h}</elements><sequence_number>1</sequence_number></Axis_Array>
      <Axis_Array><axis_name>Sample</axis_name><elements>{w}</elements><sequence_number>2</sequence_number></Axis_Array>
    </Array_2D_Image>
  </File_Area_Observational>
</Product_Observational>
"""
    )
    return path


class TestPIL:
    def test_png_8bit_exact(self, tmp_path):
        a = np.arange(256, dtype=np.uint8).reshape(16, 16)
        Image.fromarray(a).save(tmp_path / "a.png")
        out = read_image(tmp_path / "a.png")
        assert out.dtype == np.float32 and out.shape == (16, 16)
        np.testing.assert_array_equal(out, a.astype(np.float32) / 255)

    def test_rgb_png_is_601_luma(self, tmp_path):
        rng = np.random.default_rng(0)
        rgb = rng.integers(0, 256, (12, 10, 3), dtype=np.uint8)
        Image.fromarray(rgb).save(tmp_path / "c.png")
        out = read_image(tmp_path / "c.png")
        luma = rgb.astype(np.float64) @ np.array([0.299, 0.587, 0.114]) / 255
        np.testing.assert_allclose(out, luma, atol=1 / 255 + 1e-6)
        # bit-identical to PIL's own "L" conversion (how the Mars cells were made)
        np.testing.assert_array_equal(out, np.array(Image.fromarray(rgb).convert("L")) / np.float32(255))

    def test_png_16bit(self, tmp_path):
        a = (np.arange(100).reshape(10, 10) * 650).astype(np.uint16)
        Image.fromarray(a).save(tmp_path / "b.png")
        np.testing.assert_allclose(read_image(tmp_path / "b.png"), a / 65535.0, rtol=1e-6)

    def test_tiff_16bit_and_float(self, tmp_path):
        a = (np.arange(64).reshape(8, 8) * 1000).astype(np.uint16)
        Image.fromarray(a).save(tmp_path / "u.tif")
        np.testing.assert_allclose(read_image(tmp_path / "u.tif"), a / 65535.0, rtol=1e-6)
        f = np.linspace(0, 1, 64, dtype=np.float32).reshape(8, 8)
        Image.fromarray(f).save(tmp_path / "f.tiff")
        np.testing.assert_allclose(read_image(tmp_path / "f.tiff"), f, rtol=1e-6)
        Image.fromarray(f * 4).save(tmp_path / "f4.tiff")  # outside [0, 1]: scaled by its maximum
        np.testing.assert_allclose(read_image(tmp_path / "f4.tiff"), f, rtol=1e-6)

    def test_pil_pixel_cap(self, tmp_path):
        Image.fromarray(np.zeros((10, 12), np.uint8)).save(tmp_path / "cap.png")
        with pytest.raises(ImageReadError, match=r"cap\.png: image too large: 12x10x1 = 120 pixels > read.max_pixels 119"):
            read_image(tmp_path / "cap.png", ReadConfig(max_pixels=119))
        assert read_image(tmp_path / "cap.png", ReadConfig(max_pixels=120)).shape == (10, 12)

    def test_jpeg(self, tmp_path):
        a = np.tile(np.linspace(20, 230, 32), (32, 1)).astype(np.uint8)
        Image.fromarray(a).save(tmp_path / "j.jpg", quality=95)
        out = read_image(tmp_path / "j.jpg")
        assert out.shape == (32, 32)
        assert np.abs(out - a / 255.0).max() < 0.03


class TestPDS:
    def test_pds3_8bit_attached_label(self, tmp_path):
        a = (np.arange(60 * 80) % 256).astype(np.uint8).reshape(60, 80)
        out = read_image(write_pds3(tmp_path / "frame.IMG", a))
        assert out.dtype == np.float32 and out.shape == (60, 80)
        np.testing.assert_array_equal(out, a / np.float32(255))

    def test_pds3_12bit_in_16bit_words_bits_rule(self, tmp_path):
        a = (np.arange(30 * 20) * 6 % 4096).astype(np.uint16).reshape(30, 20)
        out = read_image(write_pds3(tmp_path / "f12.IMG", a, bit_mask=0xFFF), BITS)
        np.testing.assert_allclose(out, a / 4095.0, rtol=1e-6)
        assert out.max() == pytest.approx(a.max() / 4095.0)

    def test_pds3_16bit_full_range_bits_rule(self, tmp_path):
        a = (np.arange(12) * 5000).astype(np.uint16).reshape(3, 4)
        np.testing.assert_allclose(read_image(write_pds3(tmp_path / "f16.IMG", a), BITS), a / 65535.0, rtol=1e-6)

    def test_pds3_16bit_auto_is_percentile_stretch(self, tmp_path):
        # 0..9999 DN: the 1st / 99th percentiles (99.99 / 9899.01) map to 0 / 1
        a = np.arange(10000, dtype=np.uint16).reshape(100, 100)
        out = read_image(write_pds3(tmp_path / "s16.IMG", a))
        lo, hi = np.percentile(a, [1, 99])
        np.testing.assert_allclose(out, np.clip((a - lo) / (hi - lo), 0, 1), atol=1e-6)
        assert out[0, 0] == 0.0 and out[-1, -1] == 1.0 and out[50, 0] == pytest.approx((5000 - lo) / (hi - lo))

    def test_pds3_8bit_auto_is_bits(self, tmp_path):
        a = np.full((10, 10), 100, np.uint8)
        np.testing.assert_array_equal(read_image(write_pds3(tmp_path / "e8.IMG", a)), a / np.float32(255))

    def test_pds3_pixel_cap(self, tmp_path):
        img = write_pds3(tmp_path / "cap.IMG", np.zeros((60, 80), np.uint8))
        with pytest.raises(ImageReadError, match=r"cap\.IMG: image too large: 60x80x1 = 4800 pixels"):
            read_image(img, ReadConfig(max_pixels=4799))
        assert read_image(img, ReadConfig(max_pixels=4800)).shape == (60, 80)

    def test_read_product_meta_of_minimal_label(self, tmp_path):
        image, meta = read_product(write_pds3(tmp_path / "m.IMG", np.zeros((6, 8), np.uint8)))
        assert image.shape == (6, 8)
        assert (meta.lines, meta.samples, meta.bands, meta.sample_bits) == (6, 8, 1, 8)
        assert meta.product_id is None and meta.sol is None

    def test_pds3_detached_label(self, tmp_path):
        a = np.arange(100, dtype=np.uint8).reshape(10, 10)
        img = write_pds3(tmp_path / "det.IMG", a, detached=True)
        np.testing.assert_array_equal(read_image(img), a / np.float32(255))
        np.testing.assert_array_equal(read_image(img.with_suffix(".LBL")), a / np.float32(255))

    def test_pds3_three_bands_as_rgb(self, tmp_path):
        rng = np.random.default_rng(3)
        bands = rng.integers(0, 256, (3, 8, 12), dtype=np.uint8)
        out = read_image(write_pds3(tmp_path / "rgb.IMG", bands))
        expected = np.tensordot([0.299, 0.587, 0.114], bands.astype(np.float64) / 255, axes=1)
        np.testing.assert_allclose(out, expected, rtol=1e-5)

    def test_pds4_xml(self, tmp_path):
        a = (np.arange(12 * 10) * 3 % 256).astype(np.uint8).reshape(12, 10)
        label = write_pds4(tmp_path / "p4.xml", a)
        np.testing.assert_array_equal(read_image(label), a / np.float32(255))
        np.testing.assert_array_equal(read_image(label.with_suffix(".img")), a / np.float32(255))

    def test_pds4_label_meta(self, tmp_path):
        from asas_torch.data.pds import read_label

        label = write_pds4(tmp_path / "p4b.xml", np.zeros((12, 10), np.uint8))
        meta = read_label(label)
        assert (meta.product_id, meta.lines, meta.samples, meta.bands, meta.sample_bits) == ("p4b", 12, 10, 1, 8)
        assert meta.data_path.endswith("p4b.img") and read_label(label.with_suffix(".img")) == meta

    def test_corrupt_pds(self, tmp_path):
        p = tmp_path / "junk.IMG"
        p.write_bytes(b"\x00\x01garbage" * 20)
        with pytest.raises(ImageReadError, match=r"junk\.IMG"):
            read_image(p)


class TestErrors:
    def test_missing(self, tmp_path):
        with pytest.raises(ImageReadError, match=r"nope\.png: file not found"):
            read_image(tmp_path / "nope.png")

    def test_corrupt_png(self, tmp_path):
        p = tmp_path / "broken.png"
        p.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 50)
        with pytest.raises(ImageReadError, match=r"broken\.png: cannot decode") as info:
            read_image(p)
        assert info.value.path == str(p)
        assert isinstance(info.value, ValueError)

    def test_unknown_suffix(self, tmp_path):
        p = tmp_path / "notes.txt"
        p.write_text("hi")
        with pytest.raises(ImageReadError, match="unknown image type"):
            read_image(p)

    def test_suffix_list(self):
        assert {".png", ".jpg", ".jpeg", ".tif", ".tiff", ".img", ".xml", ".lbl"} <= set(IMAGE_SUFFIXES)


class TestConversion:
    def test_negative_floats_min_max(self):
        out = to_grayscale_float(np.array([[-1.0, 0.0], [1.0, 3.0]]))
        np.testing.assert_allclose(out, [[0.0, 0.25], [0.5, 1.0]])

    def test_nan_to_zero_and_signed_int(self):
        out = to_grayscale_float(np.array([[np.nan, 0.5]]))
        np.testing.assert_array_equal(out, np.array([[0.0, 0.5]], np.float32))
        out = to_grayscale_float(np.array([[-5, 32767]], dtype=np.int16))
        np.testing.assert_allclose(out, [[0.0, 1.0]])

    def test_rgba_drops_alpha(self):
        rgba = np.zeros((2, 2, 4), np.uint8)
        rgba[..., 0] = 255
        rgba[..., 3] = 7
        np.testing.assert_allclose(to_grayscale_float(rgba), np.full((2, 2), 0.299), rtol=1e-6)
