"""The mission-control report: self-contained HTML, embedded PNGs that
decode, the same figures as files, and a render in headless Chromium."""

import base64
import io
import re
import shutil
import subprocess

import numpy as np
import pytest
import torch
from PIL import Image

from asas_torch.config import Config
from asas_torch.data.synthetic import generate_split_scene
from asas_torch.pipeline.drive import DriveLearner, DriveRow, Frame, replay_drive
from asas_torch.pipeline.report import MissionReport
from asas_torch.pipeline.adapters import FunctionClassifier
from asas_torch.pipeline.step import RoverStep
from asas_torch.traffic.sled import lafarge_prior

CLASSES = ["sand", "bedrock", "gravel"]


def gradient_classifier(cells, intensities):
    gy, gx = torch.gradient(cells[:, 0], dim=(1, 2))
    energy = torch.hypot(gx, gy).mean(dim=(1, 2))
    return torch.where(energy > 0.045, 2, 0), torch.clamp((energy - 0.045).abs() / 0.02, max=1.0)


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    image = generate_split_scene("sand", "gravel", seed=4, height=250, width=300)[0]
    model = lafarge_prior()
    rover = RoverStep(FunctionClassifier(gradient_classifier, CLASSES), model, Config())
    learner = DriveLearner(model)
    frames = [Frame("f0", image, {"slope": 6.0}), Frame("f1", image, {"slope_map": np.full(image.shape, 12.0)})]
    rows = [DriveRow(line=i + 2, time=float(i), pitch=6.1, slip=0.3, image="f0", row=1, col=i % 3) for i in range(3)]
    rows.append(DriveRow(line=5, time=9.0, pitch=6.2, slip=0.3, image="nowhere", row=0, col=0))
    report = MissionReport(out)
    with pytest.warns(UserWarning, match="line 5"):
        replay_drive(frames, rows, rover, learner, on_step=report.on_step)
    path = report.write(learner)
    return out, path


def _img_sources(page):
    return re.findall(r"<img [^>]*src='([^']*)'", page)


def test_page_is_self_contained(report_dir):
    out, path = report_dir
    page = path.read_text()
    assert "http://" not in page and "https://" not in page and "<link" not in page
    assert not re.search(r"<script[^>]+src=", page)
    srcs = _img_sources(page)
    # 2 overlays + 2 slip-vs-slope panels + 1 threshold history (sand only)
    assert len(srcs) == 5
    assert all(s.startswith("data:image/png;base64,") for s in srcs)
    for s in srcs:
        png = base64.b64decode(s.split(",", 1)[1])
        with Image.open(io.BytesIO(png)) as im:
            im.load()
            assert im.size[0] > 50 and im.size[1] > 50


def test_same_figures_as_png_files(report_dir):
    out, path = report_dir
    files = sorted(p.name for p in (out / "figures").glob("*.png"))
    assert files == ["step_000_overlay.png", "step_000_slip_slope.png", "step_001_overlay.png",
                     "step_001_slip_slope.png", "thresholds_sand.png"]
    page = path.read_text()
    embedded = {base64.b64decode(s.split(",", 1)[1]) for s in _img_sources(page)}
    assert {(out / "figures" / f).read_bytes() for f in files} == embedded


def test_page_content(report_dir):
    page = report_dir[1].read_text()
    assert "Step 1: f0" in page and "Step 2: f1" in page
    assert "samples learned</th><td>3" in page  # the summary
    assert "image &#x27;nowhere&#x27; was never seen" in page  # the warning, escaped
    assert "slope from slope_map" in page
    assert "&amp;" not in page  # no double-escaped entities


def test_overlay_colours_big_cells_by_risk(report_dir):
    out, _ = report_dir
    from asas_torch.viz.colors import RISK_COLORS

    rgb = np.asarray(Image.open(out / "figures" / "step_001_overlay.png").convert("RGB")).astype(int)
    # the big-cell border (outermost pixel column of the grid, below the far field) has a risk colour
    border = tuple(rgb[200, 0])
    assert border in {tuple(c) for c in RISK_COLORS.values()}


def _chromium_dom(page_path, tmp_path):
    exe = shutil.which("chromium")
    if exe is None:
        pytest.skip("headless Chromium is not installed (Debian: apt-get install chromium); "
                    "the report render test needs the `chromium` command")
    profile = tmp_path / "chromium-profile"
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           f"--user-data-dir={profile}", "--virtual-time-budget=10000", "--dump-dom", page_path.as_uri()]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


def test_renders_in_headless_chromium_and_images_load(report_dir, tmp_path):
    dom = _chromium_dom(report_dir[1], tmp_path)
    loaded = re.search(r'data-images-loaded="(\d+)/(\d+)"', dom)
    assert loaded is not None, "the page's load script did not run"
    assert loaded.group(1) == loaded.group(2) == "5"
    assert 'data-images-broken="0"' in dom


def test_chromium_check_detects_a_broken_image(report_dir, tmp_path):
    page = report_dir[1].read_text()
    first = _img_sources(page)[0]
    broken = tmp_path / "broken.html"
    broken.write_text(page.replace(first, "data:image/png;base64,AAAA", 1))
    dom = _chromium_dom(broken, tmp_path)
    assert re.search(r'data-images-loaded="4/5"', dom) and 'data-images-broken="1"' in dom


def test_step_every_leaves_frames_out_but_keeps_the_history(tmp_path):
    image = generate_split_scene("sand", "gravel", seed=5, height=200, width=200)[0]
    model = lafarge_prior()
    rover = RoverStep(FunctionClassifier(gradient_classifier, CLASSES), model, Config())
    learner = DriveLearner(model)
    frames = [Frame(f"f{k}", image, {"slope": 6.0}) for k in range(3)]
    rows = [DriveRow(line=k + 2, time=float(k), pitch=6.2, slip=0.3, image=f"f{k}", row=0, col=0) for k in range(3)]
    report = MissionReport(tmp_path, step_every=2)
    replay_drive(frames, rows, rover, learner, on_step=report.on_step)
    page = report.write(learner).read_text()
    assert "Step 1: f0" in page and "Step 3: f2" in page and "Step 2: f1" not in page
    assert len(_img_sources(page)) == 2 * 2 + 1  # two shown frames + the sand history
    with pytest.raises(ValueError, match="step_every must be >= 1"):
        MissionReport(tmp_path, step_every=0)


def test_a_step_before_any_drive_sample(tmp_path):
    image = generate_split_scene("sand", "gravel", seed=6, height=200, width=200)[0]
    model = lafarge_prior()
    result = RoverStep(FunctionClassifier(gradient_classifier, CLASSES), model, Config())(image, slope=3.0, name="a")
    report = MissionReport(tmp_path)
    report.add_step(0, result, DriveLearner(model), model)
    page = report.write(DriveLearner(model)).read_text()
    assert "terrain under the rover</th><td>&ndash;" in page and "no sample yet" in page
    assert "No sample was learned during this drive." in page
    # nothing driven yet: the panel shows the terrain most of the view is (sand: 2 of 3 big columns)
    assert "Predicted slip vs slope, sand" in page
