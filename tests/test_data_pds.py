"""PDS products (asas_torch.data.pds): labels, attitude, the display mapping
and classification of the real products in ../shared/data/pds."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from asas_torch.config import ClassifierConfig, Config, ConfigError, ReadConfig, load_config
from asas_torch.data.pds import (
    META_FIELDS,
    ProductMeta,
    quaternion_to_euler_deg,
    read_label,
    read_pds,
    stretch_to_unit,
)
from asas_torch.data.readers import ImageReadError, read_image, read_product

ROOT = Path(__file__).resolve().parents[1]
NAVCAM = "NRB_701384494RAD_F0933408NCAM00200M1"

# name -> (detached label, product type, instrument, mission, sol, sclk, start, shape, bits,
#          mean of the default read (scripts/measure_pds_stretch.py), gravity vector in the label)
PRODUCTS = {
    "NRB_701384494RAD_F0933408NCAM00200M1.IMG": (
        "NRB_701384494RAD_F0933408NCAM00200M1.LBL", "RAD", "NAV_RIGHT_B", "MSL", 3423, 701384494.811,
        "2022-03-24T09:51:32.577", (1024, 1024), 16, 0.335, (-0.197834, -0.0555761, 0.978659)),
    "RLB_701384675RAS_F0933408RHAZ00337M1.IMG": (
        "RLB_701384675RAS_F0933408RHAZ00337M1.LBL", "RAS", "RHAZ_LEFT_B", "MSL", 3423, 701384675.077,
        "2022-03-24T09:54:32.845", (1024, 1024), 16, 0.157, None),
    "1n579700548ffld2fcp1981l0m1.img": (
        "1n579700548ffld2fcp1981l0m1.img.lbl", "FFL", "NAVCAM_LEFT", "MER1", 5086, 579700548.371,
        "2018-05-15T23:58:27.909", (1024, 1024), 12, 0.462, (-0.169928, -0.373917, 0.911762)),
    "1f581291004ednd2fcp1121r0m1.img": (
        "1f581291004ednd2fcp1121r0m1.img.lbl", "EDN", "FRONT_HAZCAM_RIGHT", "MER1", 5104, 581291004.496,
        "2018-06-03T09:46:09.413", (512, 512), 12, 0.367, None),
}


@pytest.fixture(scope="module")
def library():
    from asas_torch.classify import TerrainLibrary

    path = ROOT / "checkpoints" / "hog.pt"
    if not path.is_file():
        pytest.skip(f"pretrained library not found at {path}")
    return TerrainLibrary.load(path)


def classify(image: np.ndarray, library) -> np.ndarray:
    from asas_torch.classify import TerrainClassifier, descriptor_for
    from asas_torch.data import preprocess_image

    tiles = preprocess_image(image, Config().preprocess, library.reference_mean)
    clf = TerrainClassifier.from_config(library, ClassifierConfig())
    labels, _ = clf.predict(descriptor_for(library)(tiles.cells), tiles.intensities)
    return np.asarray(labels)


class TestLabels:
    @pytest.mark.parametrize("name", sorted(PRODUCTS))
    def test_label_fields(self, pds_root, name):
        detached, ptype, inst, mission, sol, sclk, start, shape, bits, _, _ = PRODUCTS[name]
        meta = read_label(pds_root / name)
        assert meta.product_id.upper() == Path(name).stem.upper()
        assert (meta.product_type, meta.instrument, meta.mission, meta.sol) == (ptype, inst, mission, sol)
        assert meta.sclk == pytest.approx(sclk, abs=1e-3)
        assert meta.start_time == start
        # LINES of the IMAGE object, not the 64-line thumbnail request group
        assert (meta.lines, meta.samples, meta.bands, meta.sample_bits) == (*shape, 1, bits)
        assert Path(meta.data_path).name == name
        # the detached label says the same
        other = read_label(pds_root / detached)
        assert {k: v for k, v in other.as_row().items() if k != "label_path"} == {
            k: v for k, v in meta.as_row().items() if k != "label_path"
        }

    def test_meta_fields_and_row(self):
        assert META_FIELDS[:3] == ("product_id", "instrument", "product_type")
        assert "rover_pitch_deg" in META_FIELDS and len(META_FIELDS) == 16
        row = ProductMeta(product_id="x", sol=3).as_row()
        assert list(row) == list(META_FIELDS) and row["sol"] == 3 and row["sclk"] is None

    @pytest.mark.parametrize("name", [n for n, v in PRODUCTS.items() if v[-1] is not None])
    def test_attitude_matches_label_gravity(self, pds_root, name):
        # The last row of R (rover -> site) is gravity in the rover frame:
        # (-sin p, cos p sin r, cos p cos r); the labels carry it measured.
        meta = read_label(pds_root / name)
        p, r = math.radians(meta.rover_pitch_deg), math.radians(meta.rover_roll_deg)
        g = (-math.sin(p), math.cos(p) * math.sin(r), math.cos(p) * math.cos(r))
        np.testing.assert_allclose(g, PRODUCTS[name][-1], atol=2e-4)

    def test_navcam_attitude_numbers(self, pds_root):
        meta = read_label(pds_root / f"{NAVCAM}.IMG")
        assert meta.rover_pitch_deg == pytest.approx(11.410, abs=1e-3)  # nose up
        assert meta.rover_roll_deg == pytest.approx(-3.250, abs=1e-3)
        assert meta.rover_yaw_deg == pytest.approx(150.197, abs=1e-3)

    def test_quaternion_convention(self):
        assert quaternion_to_euler_deg((1, 0, 0, 0)) == pytest.approx((0, 0, 0))
        h = math.sqrt(0.5)
        assert quaternion_to_euler_deg((h, 0, 0, h)) == pytest.approx((0, 0, 90))  # heading east
        c, s = math.cos(math.radians(15)), math.sin(math.radians(15))
        assert quaternion_to_euler_deg((c, 0, s, 0)) == pytest.approx((30, 0, 0))  # nose up 30
        assert quaternion_to_euler_deg((2 * c, 2 * s, 0, 0)) == pytest.approx((0, 30, 0))  # normalised first
        with pytest.raises(ValueError):
            quaternion_to_euler_deg((0, 0, 0, 0))

    def test_bad_labels(self, tmp_path):
        junk = tmp_path / "junk.IMG"
        junk.write_bytes(b"\x00\x01garbage" * 20)
        with pytest.raises(ImageReadError, match=r"junk\.IMG: no PDS3 label"):
            read_label(junk)
        with pytest.raises(ImageReadError, match=r"gone\.LBL: file not found"):
            read_label(tmp_path / "gone.LBL")
        bad = tmp_path / "bad.xml"
        bad.write_text("<Product_Observational><not closed")
        with pytest.raises(ImageReadError, match=r"bad\.xml: cannot parse PDS4 label"):
            read_label(bad)


class TestProducts:
    @pytest.mark.parametrize("name", sorted(PRODUCTS))
    def test_read_shape_range_mean(self, pds_root, name):
        *_, shape, _, mean, _ = PRODUCTS[name]
        image, meta = read_pds(pds_root / name)
        assert image.shape == shape and image.dtype == np.float32
        assert image.min() >= 0.0 and image.max() <= 1.0
        assert image.mean() == pytest.approx(mean, abs=0.01)
        p1, p99 = np.percentile(image, [1, 99])
        assert p1 <= 0.01 and p99 >= 0.99  # the [1, 99] stretch fills the range
        assert meta.product_type == PRODUCTS[name][1]
        # read_image / read_product and the detached label give the same pixels
        np.testing.assert_array_equal(read_image(pds_root / name), image)
        np.testing.assert_array_equal(read_product(pds_root / PRODUCTS[name][0])[0], image)

    def test_bits_rule_on_request(self, pds_root):
        image, _ = read_pds(pds_root / "1f581291004ednd2fcp1121r0m1.img", ReadConfig(pds_scaling="bits"))
        # label MEAN 541.888 DN of 12 bits
        assert image.mean() == pytest.approx(541.888 / 4095, abs=1e-4)
        nav, _ = read_pds(pds_root / f"{NAVCAM}.IMG", ReadConfig(pds_scaling="bits"))
        assert nav.mean() < 0.01  # why "auto" stretches: 16-bit RAD by bits is black

    @pytest.mark.parametrize("name", sorted(PRODUCTS))
    def test_classifies_like_its_8bit_png(self, pds_root, name, library, tmp_path):
        image, _ = read_pds(pds_root / name)
        png = tmp_path / f"{Path(name).stem}.png"
        Image.fromarray(np.round(image * 255).astype(np.uint8)).save(png)
        a, b = classify(image, library), classify(read_image(png), library)
        assert a.shape == b.shape and a.size > 50
        assert (a == b).mean() >= 0.95

    def test_navcam_is_gravel_and_bedrock(self, pds_root, library):
        labels = classify(read_pds(pds_root / f"{NAVCAM}.IMG")[0], library)
        classes = ClassifierConfig().classes
        share = {c: float((labels == i).mean()) for i, c in enumerate(classes)}
        # measured: sand 0.03, bedrock 0.32, gravel 0.65 (scripts/measure_pds_stretch.py)
        assert share["sand"] <= 0.10
        assert share["gravel"] + share["bedrock"] >= 0.90
        assert share["gravel"] >= 0.50


class TestPixelCap:
    def test_pds_refused_from_label_before_data(self, pds_root, tmp_path):
        # Keep only the label part of the file: a decode would fail, so the
        # "too large" error proves the data was never touched.
        src = pds_root / "1f581291004ednd2fcp1121r0m1.img"
        cut = tmp_path / src.name
        raw = src.read_bytes()
        cut.write_bytes(raw[: len(raw) - 400_000])  # the label and the start of the data only
        with pytest.raises(ImageReadError):
            read_pds(cut)  # without the cap the truncated data cannot be read
        with pytest.raises(ImageReadError, match=r"image too large: 512x512x1 = 262144 pixels > read.max_pixels 1000"):
            read_pds(cut, ReadConfig(max_pixels=1000))
        with pytest.raises(ImageReadError, match=r"1f581291004ednd2fcp1121r0m1\.img: image too large"):
            read_image(cut, ReadConfig(max_pixels=262143))

    def test_copy_reads_at_the_cap(self, pds_root, tmp_path):
        src = pds_root / "1f581291004ednd2fcp1121r0m1.img"
        shutil.copy(src, tmp_path / src.name)
        image, _ = read_pds(tmp_path / src.name, ReadConfig(max_pixels=512 * 512))
        assert image.shape == (512, 512)

    def test_pil_refused_before_load(self, tmp_path, monkeypatch):
        Image.fromarray(np.zeros((40, 50), np.uint8)).save(tmp_path / "big.png")

        def no_load(self):
            raise AssertionError("decoded although over the cap")

        monkeypatch.setattr(Image.Image, "load", no_load)
        with pytest.raises(ImageReadError, match=r"big\.png: image too large: 50x40x1 = 2000 pixels"):
            read_image(tmp_path / "big.png", ReadConfig(max_pixels=1999))

    def test_default_cap(self):
        assert ReadConfig().max_pixels == 50_000_000


class TestStretchAndConfig:
    def test_stretch_numbers(self):
        a = np.arange(101, dtype=np.float64)
        out = stretch_to_unit(a, [10, 90])
        assert out[10] == pytest.approx(0.0) and out[90] == pytest.approx(1.0)
        assert out[50] == pytest.approx(0.5) and out[0] == 0.0 and out[100] == 1.0
        valid = a >= 50  # percentiles over valid pixels only
        assert stretch_to_unit(a, [0, 100], valid)[75] == pytest.approx(0.5)
        np.testing.assert_array_equal(stretch_to_unit(np.full((3, 3), 7.0), [1, 99]), 0.0)
        assert stretch_to_unit(a, [10, 90], out_range=(0.2, 0.6))[50] == pytest.approx(0.4)

    @pytest.mark.parametrize("dtype,top", [(np.int16, 4096), (np.uint16, 65535), (np.uint8, 255), (">i2", 900)])
    def test_integer_table_path_equals_float_path(self, dtype, top):
        """8/16-bit data takes a histogram + lookup-table path: bit-identical
        to the float path (numpy's linear percentiles), valid mask included."""
        rng = np.random.default_rng(7)
        a = (rng.integers(0, top, (300, 257)) + 3).astype(dtype)
        valid = rng.random(a.shape) > 0.1
        for q in ([1, 99], [0.5, 99.5], [0, 100], [10, 90]):
            np.testing.assert_array_equal(stretch_to_unit(a, q, valid), stretch_to_unit(a.astype(np.float64), q, valid))
        np.testing.assert_array_equal(stretch_to_unit(np.full((4, 4), 9, np.int16), [1, 99]), 0.0)

    def test_read_section(self, tmp_path):
        cfg = load_config(ROOT / "configs" / "default.yaml")
        assert cfg.read == ReadConfig()
        assert cfg.read.pds_scaling == "auto" and cfg.read.stretch_percentiles == [1.0, 99.0]
        assert load_config(None, ["read.pds_scaling=bits"]).read.pds_scaling == "bits"
        with pytest.raises(ConfigError, match="read.pds_scaling"):
            load_config(None, ["read.pds_scaling=gamma"])
        with pytest.raises(ConfigError, match="read.max_pixel"):
            load_config(None, ["read.max_pixel=3"])

    def test_read_product_png(self, tmp_path):
        Image.fromarray(np.zeros((30, 20, 3), np.uint8)).save(tmp_path / "frame_7.png")
        image, meta = read_product(tmp_path / "frame_7.png")
        assert image.shape == (30, 20)
        assert (meta.product_id, meta.lines, meta.samples, meta.bands) == ("frame_7", 30, 20, 3)
        assert meta.sol is None and meta.rover_pitch_deg is None
