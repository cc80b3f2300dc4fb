"""The archive index (build / write / read), the where language and `asas index`."""

import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from asas_torch.cli import main
from asas_torch.data.index import (
    INDEX_SCHEMA,
    ArchiveIndexError,
    Clause,
    build_index,
    camera_of,
    parse_where,
    read_index,
    select,
)

NRB = "NRB_701384494RAD_F0933408NCAM00200M1"
RLB = "RLB_701384675RAS_F0933408RHAZ00337M1"
MER_N = "1n579700548ffld2fcp1981l0m1"
MER_F = "1f581291004ednd2fcp1121r0m1"


@pytest.fixture(scope="module")
def volume(pds_root, tmp_path_factory):
    """Four real products in nested folders, plus a PNG, a corrupt PNG, a
    corrupt label, a truncated data file and an output folder."""
    root = tmp_path_factory.mktemp("index") / "vol"
    for folder, stem in {"msl/sol3423/ncam": NRB, "msl/sol3423/rhaz": RLB,
                         "mer/sol5086": MER_N, "mer/sol5104": MER_F}.items():
        (root / folder).mkdir(parents=True)
        for f in pds_root.glob(stem + "*"):
            shutil.copy(f, root / folder / f.name)
    extra = root / "extra"
    extra.mkdir()
    Image.fromarray(np.zeros((20, 30, 3), np.uint8)).save(extra / "frame.png")
    (extra / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\nbroken")
    (extra / "bad.LBL").write_text("not a label at all\n")
    # An attached-label product cut short: the label parses, the image does not fit.
    (extra / "cut.img").write_bytes((pds_root / f"{MER_F}.img").read_bytes()[:100_000])
    (root / "out").mkdir()
    Image.fromarray(np.zeros((8, 8), np.uint8)).save(root / "out" / "overlay.png")
    return root


@pytest.fixture(scope="module")
def index(volume):
    """``(table, rows by file name)`` of the volume, output folder excluded."""
    table = build_index([volume], volume.parent / "index.parquet", workers=0, progress=False,
                        exclude=[volume / "out"])
    return table, {r["path"].rsplit("/", 1)[-1]: r for r in table.to_pylist()}


class TestBuild:
    def test_one_row_per_product(self, index):
        table, rows = index
        assert table.schema.equals(INDEX_SCHEMA, check_metadata=False)
        assert sorted(rows) == sorted([f"{NRB}.IMG", f"{RLB}.IMG", f"{MER_N}.img", f"{MER_F}.img",
                                       "frame.png", "broken.png", "bad.LBL", "cut.img"])
        assert table.column("path").to_pylist() == sorted(table.column("path").to_pylist())

    def test_schema_holds_every_meta_field(self):
        from asas_torch.data.pds import META_FIELDS

        assert set(META_FIELDS) <= set(INDEX_SCHEMA.names)
        assert INDEX_SCHEMA.names[:2] == ["path", "key"]
        assert INDEX_SCHEMA.names[-3:] == ["size_bytes", "readable", "reason"]
        assert INDEX_SCHEMA.field("sol").type == pa.int64() and INDEX_SCHEMA.field("sclk").type == pa.float64()

    def test_real_products(self, index, volume):
        _, rows = index
        expect = {  # name: (sol, instrument, camera, mission, type, lines, bits, size_bytes)
            f"{NRB}.IMG": (3423, "NAV_RIGHT_B", "NAVCAM", "MSL", "RAD", 1024, 16, 2146304),
            f"{RLB}.IMG": (3423, "RHAZ_LEFT_B", "HAZCAM", "MSL", "RAS", 1024, 16, 2146304),
            f"{MER_N}.img": (5086, "NAVCAM_LEFT", "NAVCAM", "MER1", "FFL", 1024, 12, 2140160),
            f"{MER_F}.img": (5104, "FRONT_HAZCAM_RIGHT", "HAZCAM", "MER1", "EDN", 512, 12, 563200),
        }
        for name, (sol, instrument, camera, mission, kind, lines, bits, size) in expect.items():
            r = rows[name]
            got = (r["sol"], r["instrument"], r["camera"], r["mission"], r["product_type"], r["lines"],
                   r["sample_bits"], r["size_bytes"])
            assert got == (sol, instrument, camera, mission, kind, lines, bits, size), name
            assert r["samples"] == lines and r["bands"] == 1
            assert r["readable"] is True and r["reason"] == ""
            assert r["product_id"] == name.rsplit(".", 1)[0].upper()
            assert r["key"] == str((volume / r["path"]).resolve())
        assert rows[f"{NRB}.IMG"]["label_path"].endswith(f"{NRB}.LBL")
        assert rows[f"{NRB}.IMG"]["data_path"].endswith(f"{NRB}.IMG")
        assert rows[f"{NRB}.IMG"]["sclk"] == pytest.approx(701384494.811)
        assert rows[f"{NRB}.IMG"]["start_time"] == "2022-03-24T09:51:32.577"
        assert rows[f"{NRB}.IMG"]["rover_pitch_deg"] == pytest.approx(11.41, abs=0.01)

    def test_png_from_its_header(self, index):
        r = index[1]["frame.png"]
        assert (r["product_id"], r["lines"], r["samples"], r["bands"], r["sample_bits"]) == ("frame", 20, 30, 3, 8)
        assert r["readable"] is True and r["reason"] == ""
        assert r["instrument"] is None and r["camera"] is None and r["sol"] is None and r["label_path"] is None

    def test_unreadable_rows_have_reasons(self, index):
        _, rows = index
        cut = rows["cut.img"]
        assert cut["readable"] is False and cut["size_bytes"] == 100_000 and cut["sol"] == 5104
        assert cut["reason"] == ("data file cut.img holds 100000 bytes; the image needs at least 524288 "
                                 "(512 lines x 512 samples x 1 bands x 2 bytes)")
        assert rows["bad.LBL"]["readable"] is False and "no PDS3 label" in rows["bad.LBL"]["reason"]
        assert rows["broken.png"]["readable"] is False
        assert rows["broken.png"]["reason"].startswith("cannot read image header")
        assert sum(r["readable"] for r in rows.values()) == 5

    def test_workers_keep_order_and_values(self, volume, index):
        pooled = build_index([volume], workers=2, progress=False, exclude=[volume / "out"])
        assert pooled.to_pylist() == index[0].to_pylist()

    def test_exclude(self, volume, index):
        everything = build_index([volume], workers=0, progress=False)
        assert everything.num_rows == index[0].num_rows + 1
        assert str(volume / "out" / "overlay.png") in everything.column("path").to_pylist()
        assert str(volume / "out" / "overlay.png") not in index[0].column("path").to_pylist()

    def test_negative_workers(self, volume):
        with pytest.raises(ValueError, match="workers must be >= 0, got -1"):
            build_index([volume], workers=-1)


class TestFile:
    def test_written_atomically_and_read_back(self, index, volume):
        path = volume.parent / "index.parquet"
        back = read_index(path)
        assert back.to_pylist() == index[0].to_pylist()
        assert [p.name for p in volume.parent.iterdir() if p.name.endswith(".tmp")] == []

    def test_rewrite_replaces(self, tmp_path, volume):
        out = tmp_path / "i.parquet"
        build_index([volume / "extra" / "frame.png"], out, workers=0, progress=False)
        build_index([volume / "mer"], out, workers=0, progress=False)
        assert read_index(out).num_rows == 2
        assert sorted(p.name for p in tmp_path.iterdir()) == ["i.parquet"]

    def test_not_an_index(self, tmp_path):
        with pytest.raises(ArchiveIndexError, match=r"nope\.parquet: no such index file"):
            read_index(tmp_path / "nope.parquet")
        (tmp_path / "text.parquet").write_text("hello")
        with pytest.raises(ArchiveIndexError, match=r"text\.parquet: not an archive index \(cannot read it as Parquet"):
            read_index(tmp_path / "text.parquet")
        pq.write_table(pa.table({"path": ["a.png"], "sol": [1]}), tmp_path / "other.parquet")
        with pytest.raises(ArchiveIndexError, match=r"other\.parquet: not an archive index: missing column\(s\) "
                                                    r"key, product_id, .*readable, reason"):
            read_index(tmp_path / "other.parquet")
        bad = _table([{}]).set_column(INDEX_SCHEMA.get_field_index("sol"), "sol", pa.array(["x"]))
        pq.write_table(bad, tmp_path / "typed.parquet")
        with pytest.raises(ArchiveIndexError, match=r"typed\.parquet: not an archive index: sol is string, "
                                                    r"expected int64"):
            read_index(tmp_path / "typed.parquet")


class TestCamera:
    @pytest.mark.parametrize("instrument, camera", [
        ("NAV_RIGHT_B", "NAVCAM"), ("NAVCAM_LEFT", "NAVCAM"), ("RHAZ_LEFT_B", "HAZCAM"),
        ("FRONT_HAZCAM_RIGHT", "HAZCAM"), ("FHAZ_LEFT_A", "HAZCAM"), ("MAST_LEFT", "MASTCAM"),
        ("MCZ_RIGHT", "MASTCAM"), ("PANCAM_LEFT", "PANCAM"), ("MAHLI", "MAHLI"), ("MI", "MICRO_IMAGER"),
        ("MICROSCOPIC_IMAGER", "MICRO_IMAGER"), ("CHEMCAM_RMI", "OTHER"), ("nav_left_a", "NAVCAM"),
        (None, None), ("", None),
    ])
    def test_camera_of(self, instrument, camera):
        assert camera_of(instrument) == camera


# --------------------------------------------------------------------------
# The where language on hand-made tables
# --------------------------------------------------------------------------

_DEFAULTS = {"readable": True, "reason": "", "size_bytes": 0}


def _table(rows):
    full = []
    for i, r in enumerate(rows):
        row = {name: None for name in INDEX_SCHEMA.names}
        row.update(_DEFAULTS, path=f"p{i}.img", key=f"/abs/p{i}.img")
        row.update(r)
        full.append(row)
    return pa.Table.from_pylist(full, schema=INDEX_SCHEMA)


HAND = _table([
    {"instrument": "NAV_RIGHT_B", "camera": "NAVCAM", "sol": 150, "mission": "MSL", "rover_pitch_deg": 2.5},
    {"instrument": "RHAZ_LEFT_B", "camera": "HAZCAM", "sol": 200, "mission": "MSL", "rover_pitch_deg": -1.0},
    {"instrument": "NAVCAM_LEFT", "camera": "NAVCAM", "sol": 99, "mission": "MER1", "rover_pitch_deg": 0.0},
    {"instrument": "NAV_LEFT_A", "camera": "NAVCAM", "sol": 100, "mission": "MSL", "readable": False,
     "reason": "data file too small"},
    {"instrument": None, "camera": None, "sol": None, "product_id": "frame one"},
    {"instrument": "NAVCAM_RIGHT", "camera": "NAVCAM", "sol": 201, "mission": "MER1",
     "start_time": "2018-05-15T23:58:27.909"},
])


def _names(where):
    return [p.name for p in select(HAND, where)]


class TestSelect:
    def test_the_example(self):
        assert _names("camera=NAVCAM and sol between 100 and 200") == ["p0.img"]

    def test_no_filter_is_every_readable_row(self):
        assert _names(None) == ["p0.img", "p1.img", "p2.img", "p4.img", "p5.img"]
        assert _names("  ") == _names(None)

    def test_comparisons(self):
        assert _names("sol = 200") == _names("sol == 200") == ["p1.img"]
        assert _names("sol != 200") == ["p0.img", "p2.img", "p5.img"]  # null sol never matches
        assert _names("sol < 150") == ["p2.img"]
        assert _names("sol <= 150") == ["p0.img", "p2.img"]
        assert _names("sol > 200") == ["p5.img"]
        assert _names("sol >= 200") == ["p1.img", "p5.img"]
        assert _names("sol>199.5") == ["p1.img", "p5.img"]
        assert _names("rover_pitch_deg < -0.5") == ["p1.img"]
        assert _names("rover_pitch_deg between -1 and 0") == ["p1.img", "p2.img"]

    def test_strings_ignore_case(self):
        assert _names("instrument = nav_right_b") == ["p0.img"]
        assert _names("instrument = NAVCAM") == []  # exact: the camera column is the family
        assert _names("camera in (hazcam, 'NavCam') and mission = mer1") == ["p2.img", "p5.img"]
        assert _names("product_id = 'FRAME ONE'") == ["p4.img"]
        assert _names('start_time >= "2018-05-15" and start_time < 2018-05-16') == ["p5.img"]
        assert _names("mission != msl") == ["p2.img", "p5.img"]

    def test_keywords_ignore_case_and_in_lists(self):
        assert _names("SOL BETWEEN 100 AND 200 And Camera = navcam") == ["p0.img"]
        assert _names("sol in (99, 201)") == ["p2.img", "p5.img"]
        assert _names("sol IN (99.0,150)") == ["p0.img", "p2.img"]
        assert _names("readable = false") == []  # unreadable rows are never selected

    def test_paths_as_found_in_order(self):
        t = _table([{"sol": 1}, {"sol": 1}]).set_column(0, "path", pa.array(["../b/x.IMG", "a/y.png"]))
        assert [str(p) for p in select(t, "sol = 1")] == ["../b/x.IMG", "a/y.png"]

    def test_parsed_values(self):
        w = parse_where("camera=NAVCAM and sol between 100 and 200 and sclk in (1, 2.5) and readable = yes")
        assert w.clauses == (
            Clause("camera", "=", ("navcam",)),
            Clause("sol", "between", (100, 200)),
            Clause("sclk", "in", (1, 2.5)),
            Clause("readable", "=", (True,)),
        )
        assert parse_where("product_id = 007").clauses[0].values == ("007",)


class TestWhereErrors:
    @pytest.mark.parametrize("text, message", [
        ("sol between 100 200", r"'sol between 100 200': expected 'and' after 'sol between 100', found '200' "
                                r"at character 17"),
        ("sol >", r"expected a value for sol, found the end at character 6"),
        ("sol = abc", r"sol holds numbers; 'abc' is not a number at character 7"),
        ("sol = 1 or sol = 2", r"expected 'and' or the end, found 'or' at character 9"),
        ("camera = 'NAVCAM", r"unterminated string \(the ' is never closed\) at character 10"),
        ("sol in 1, 2", r"expected '\(' after 'sol in', found '1' at character 8"),
        ("sol in (1 2)", r"expected ',' or '\)' in the list of sol, found '2' at character 11"),
        ("sol ! 3", r"unexpected character '!' at character 5"),
        ("sol like 3", r"expected an operator .* after 'sol', found 'like' at character 5"),
        ("readable = maybe", r"readable is true or false, not 'maybe' at character 12"),
        ("= 3", r"expected a field name, found '=' at character 1"),
        ("sol = 3 and", r"expected a field name, found the end at character 12"),
        ("", r"bad where expression '': it is empty"),
    ])
    def test_malformed(self, text, message):
        with pytest.raises(ValueError, match=message):
            parse_where(text)

    def test_unknown_field_lists_the_columns(self):
        with pytest.raises(ValueError, match=r"unknown field 'planet' \(fields: path, key, product_id, instrument, "
                                             r"camera, .*, readable, reason\) at character 1"):
            select(HAND, "planet = mars")

    @settings(max_examples=300, deadline=None)
    @given(st.text(max_size=60))
    def test_any_text_parses_or_raises_value_error(self, text):
        try:
            where = parse_where(text)
        except ValueError:
            return
        where.mask(HAND)  # whatever parses can be applied

    @settings(max_examples=200, deadline=None)
    @given(
        st.sampled_from(["sol", "rover_pitch_deg", "sclk", "camera", "instrument", "mission", "product_id",
                         "readable", "bands"]),
        st.sampled_from(["=", "==", "!=", "<", "<=", ">", ">=", "between", "in"]),
        st.lists(st.one_of(st.integers(-10**20, 10**20), st.floats(allow_nan=False), st.sampled_from(
            ["NAVCAM", "nav_right_b", "'MSL'", "true", "0", "1e3", "-2.5"])), min_size=1, max_size=3),
    )
    def test_grammar_built_expressions(self, field, op, values):
        texts = [str(v) for v in values]
        if op == "between":
            text = f"{field} between {texts[0]} and {texts[-1]}"
        elif op == "in":
            text = f"{field} in ({', '.join(texts)})"
        else:
            text = f"{field} {op} {texts[0]}"
        try:
            where = parse_where(text)
        except ValueError as exc:
            assert repr(text) in str(exc)
            return
        mask = where.mask(HAND)
        assert mask.shape == (HAND.num_rows,) and mask.dtype == bool


# --------------------------------------------------------------------------
# asas index, end to end
# --------------------------------------------------------------------------


class TestCLI:
    def test_index_command(self, volume, tmp_path, capsys):
        out = tmp_path / "idx" / "index.parquet"
        rc = main(["index", str(volume), "-o", str(out), "--workers", "0", "--no-progress",
                   "--exclude", str(volume / "out")])
        assert rc == 0
        text = capsys.readouterr().out
        assert "asas index: 8 products (5 readable, 3 unreadable)" in text
        assert "unreadable " + str(volume / "extra" / "cut.img") + ": data file cut.img holds 100000 bytes" in text
        table = read_index(out)
        assert table.num_rows == 8
        assert [p.name for p in select(table, "camera = NAVCAM")] == [f"{MER_N}.img", f"{NRB}.IMG"]
        assert [p.name for p in select(table, "sol = 3423 and instrument = rhaz_left_b")] == [f"{RLB}.IMG"]

    def test_errors_are_one_line(self, tmp_path, capsys):
        assert main(["index", str(tmp_path / "missing"), "-o", str(tmp_path / "i.parquet")]) == 2
        assert "asas index: error: " + str(tmp_path / "missing") + ": no such file or folder" in capsys.readouterr().err
        assert main(["index", str(tmp_path), "-o", str(tmp_path / "i.parquet"), "--workers", "-1"]) == 2
        assert "--workers must be >= 0, got -1" in capsys.readouterr().err
        assert not (tmp_path / "i.parquet").exists()
