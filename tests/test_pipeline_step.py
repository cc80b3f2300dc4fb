"""The rover step: a sand | gravel scene at known slopes -> terrain grid,
big-grid majorities and risk levels from a hand-made trafficability model."""

import numpy as np
import pytest
import torch

from asas_torch.config import Config
from asas_torch.data.synthetic import generate_split_scene
from asas_torch.pipeline.slope import SlopeInputError
from asas_torch.pipeline.adapters import FunctionClassifier, as_classifier
from asas_torch.pipeline.risk import compose_risk_map, predict_risk
from asas_torch.pipeline.step import RoverStep, run_step
from _libraries import small_library

CLASSES = ["sand", "bedrock", "gravel"]


class HandModel:
    """Risk by fixed thresholds per terrain (L2M, M2H), expected slip = slope/100."""

    terrains = ("gravel", "sand")

    def __init__(self, thresholds=None):
        self.th = thresholds or {"sand": (10.0, 20.0), "gravel": (20.0, 30.0)}
        self.calls = 0

    def predict_many(self, terrains, slopes):
        self.calls += 1
        slopes = torch.as_tensor(slopes, dtype=torch.float64)
        codes = []
        for t, s in zip(terrains, slopes.tolist()):
            l2m, m2h = self.th[t]
            codes.append(2 if s >= m2h else 1 if s >= l2m else 0)
        return {"expected_slip": slopes / 100, "risk_factor": slopes / 200, "risk_level": torch.tensor(codes)}


def gradient_classifier(cells, intensities):
    """Texture by mean gradient magnitude: gravel is rough, sand smooth."""
    gy, gx = torch.gradient(cells[:, 0], dim=(1, 2))
    energy = torch.hypot(gx, gy).mean(dim=(1, 2))
    labels = torch.where(energy > 0.045, 2, 0)
    conf = torch.clamp((energy - 0.045).abs() / 0.02, max=1.0)
    return labels, conf


H, W, S = 300, 400, 50  # far field 120 rows -> a 3 x 8 grid of 50-pixel cells


def _slope_map():
    smap = np.zeros((H, W))
    for r in range(3):
        rows = slice(120 + 50 * r, 170 + 50 * r)
        smap[rows, : W // 2] = 5.0 + 6 * r  # sand: 5, 11, 17
        smap[rows, W // 2 :] = 18.0 + 6 * r  # gravel: 18, 24, 30
    return smap


@pytest.fixture(scope="module")
def scene():
    image, mask = generate_split_scene("sand", "gravel", seed=3, height=H, width=W)
    return image, mask


@pytest.fixture(scope="module")
def step(scene):
    model = HandModel()
    clf = FunctionClassifier(gradient_classifier, CLASSES)
    result = run_step(scene[0], clf, model, slope_map=_slope_map(), config=Config(), name="split")
    return result, model


def test_terrain_grid(step):
    risk = step[0].risk
    assert risk.grid_shape == (3, 8)
    expected = np.array([[0] * 4 + [2] * 4] * 3)
    np.testing.assert_array_equal(risk.labels, expected)
    assert risk.terrain_names()[0, 0] == "sand" and risk.terrain_names()[2, 7] == "gravel"
    np.testing.assert_array_equal(risk.origins[1, 3], [170, 150])


def test_slopes_and_risk_levels_per_cell(step):
    risk = step[0].risk
    np.testing.assert_allclose(risk.slopes[:, 0], [5, 11, 17])
    np.testing.assert_allclose(risk.slopes[:, 7], [18, 24, 30])
    levels = risk.risk_level
    assert levels[:, 0].tolist() == ["low", "medium", "medium"]  # sand L2M 10, M2H 20
    assert levels[:, 7].tolist() == ["low", "medium", "high"]  # gravel L2M 20, M2H 30
    np.testing.assert_allclose(risk.expected_slip, risk.slopes / 100)


def test_big_grid_majorities_and_risk(step):
    result, model = step
    risk = result.risk
    # columns 0-1 | 2-4 | 5-7: the middle block is 2 sand + 1 gravel per row
    np.testing.assert_array_equal(risk.big.col_bounds, [0, 2, 5, 8])
    np.testing.assert_array_equal(risk.big.labels, [[0, 0, 2]] * 3)
    np.testing.assert_allclose(risk.big.confidence, [[1, 2 / 3, 1]] * 3)
    # big-cell slope = mean of its sub-cells: middle block (2 x sand + gravel) / 3
    np.testing.assert_allclose(risk.big_slopes[:, 1], [(5 + 5 + 18) / 3, (11 + 11 + 24) / 3, (17 + 17 + 30) / 3])
    assert risk.big_risk_level[:, 1].tolist() == ["low", "medium", "high"]  # sand at 9.3, 15.3, 21.3
    assert risk.big_risk_level[:, 2].tolist() == ["low", "medium", "high"]
    assert model.calls == 1  # one lookup for all sub-cells and big cells
    # the spread behind the middle column: its 2 sand + 1 gravel sub-cells per row
    np.testing.assert_allclose(risk.big_risk_share[0, 1], [1, 0, 0, 0])  # sand 5, gravel 18: low
    np.testing.assert_allclose(risk.big_risk_share[2, 1], [0, 2 / 3, 1 / 3, 0])  # sand 17 medium, gravel 30 high
    assert risk.big_worst_risk[:, 1].tolist() == ["low", "medium", "high"]
    assert risk.big_worst_risk[:, 0].tolist() == ["low", "medium", "medium"]
    recs = risk.records()
    assert len(recs) == 24 and recs[4]["terrain"] == "gravel" and recs[4]["big_col"] == 1


def test_rover_step_class_equals_function(scene, step):
    rover = RoverStep(FunctionClassifier(gradient_classifier, CLASSES), HandModel())
    again = rover(scene[0], slope_map=_slope_map(), name="split")
    np.testing.assert_array_equal(again.risk.labels, step[0].risk.labels)
    np.testing.assert_array_equal(again.risk.big_risk_level, step[0].risk.big_risk_level)


def test_single_slope_and_unknown_threshold(scene):
    cfg = Config()
    cfg.pipeline.unknown_threshold = 0.7  # the 2/3 middle column becomes unknown
    res = run_step(scene[0], FunctionClassifier(gradient_classifier, CLASSES), HandModel(), slope=12.0, config=cfg)
    assert (res.risk.slopes == 12.0).all()
    assert res.risk.big.labels[:, 1].tolist() == [-1, -1, -1]
    assert res.risk.big_risk_level[:, 1].tolist() == ["no data"] * 3
    assert res.risk.big_risk_level[:, 0].tolist() == ["medium"] * 3


def test_image_and_slope_map_of_different_sizes(scene):
    clf = FunctionClassifier(gradient_classifier, CLASSES)
    with pytest.raises(SlopeInputError, match=r"slope map of frame_7: shape \(300, 399\) does not match the image's \(300, 400\)"):
        run_step(scene[0], clf, HandModel(), slope_map=np.zeros((300, 399)), name="frame_7")


def test_no_data_for_unknown_terrain_and_missing_slope():
    model = HandModel()
    out = predict_risk(model, ["sand", "bedrock", None, "gravel"], [12.0, 5.0, 5.0, float("nan")])
    assert out["risk_level"].tolist() == ["medium", "no data", "no data", "no data"]
    assert np.isnan(out["expected_slip"][1:]).all() and out["expected_slip"][0] == pytest.approx(0.12)


def test_compose_cell_unknown_threshold():
    cfg = Config().pipeline
    cfg.cell_unknown_threshold = 0.5
    labels = np.array([[0, 0], [2, 2]])
    conf = np.array([[0.9, 0.4], [0.9, 0.9]])
    risk = compose_risk_map(labels, conf, np.full((2, 2), 15.0), CLASSES, HandModel(), cfg)
    assert risk.labels[0, 1] == -1 and risk.risk_level[0, 1] == "no data"
    assert risk.risk_level[0, 0] == "medium" and risk.risk_level[1, 0] == "low"




def test_real_library_classifies_the_split_scene(scene):
    from asas_torch.pipeline.adapters import LibraryClassifier
    from asas_torch.traffic import TrafficabilityModel

    cfg = Config()
    cfg.classifier.k = 5
    lib = small_library(cfg)
    model = TrafficabilityModel()
    for _ in range(5):  # hand-made: sand slips 30 % from 10 degrees on, gravel stays at 5 %
        model.add_many(["sand"] * 40 + ["gravel"] * 40, list(np.arange(0, 40, 1.0)) * 2,
                       [0.05] * 10 + [0.3] * 30 + [0.05] * 40)
    # gravel: low wherever it has data (0..39); no data above 39 counts as high
    assert model.thresholds("sand") == (10, 10) and model.thresholds("gravel") == (40, 40)
    res = RoverStep(lib, model, cfg)(scene[0], slope_map=_slope_map())
    expected = np.array([[0] * 4 + [2] * 4] * 3)
    np.testing.assert_array_equal(res.risk.labels, expected)
    np.testing.assert_array_equal(res.risk.big.labels, [[0, 0, 2]] * 3)
    # sand at 5 / 11 / 17 degrees: low, high, high; gravel never above low
    assert res.risk.risk_level[:, 0].tolist() == ["low", "high", "high"]
    assert set(res.risk.risk_level[:, 4:].ravel()) == {"low"}
    assert isinstance(as_classifier(lib), LibraryClassifier)


def test_library_classifier_add_grows_the_fifo_library(scene):
    from asas_torch.pipeline.adapters import LibraryClassifier

    cfg = Config()
    cfg.classifier.k = 5
    lib = small_library(cfg)
    lib.set_capacity(20)  # FIFO: each class keeps its newest 20 cells
    clf = LibraryClassifier(lib, cfg)
    res = run_step(scene[0], clf, HandModel(), slope=5.0, config=cfg)
    oldest_bedrock = lib.order[lib.labels == 1].min().item()
    clf.add(res.cells.cells[:2], ["bedrock", "bedrock"])
    assert len(lib) == 60 and lib.counts()["bedrock"] == 20
    assert lib.order[lib.labels == 1].min().item() == oldest_bedrock + 2  # the two oldest were evicted
    expected = LibraryClassifier(lib, cfg).describe(res.cells.cells[:2])
    torch.testing.assert_close(lib.descriptors[-2:], expected)


class TableModel:
    """Risk factor and level per terrain, whatever the slope (hand-checkable)."""

    terrains = ("sand", "gravel")
    table = {"sand": (0.8, 2), "gravel": (0.0, 0)}  # sand high (RF 0.8), gravel low (RF 0)

    def predict_many(self, terrains, slopes):
        rf = [self.table[t][0] for t in terrains]
        return {"risk_factor": torch.tensor(rf, dtype=torch.float64),
                "expected_slip": torch.zeros(len(rf), dtype=torch.float64),
                "risk_level": torch.tensor([self.table[t][1] for t in terrains])}


def test_uncertain_risk_equals_the_hand_computed_values():
    from asas_torch.pipeline.risk import uncertain_risk

    # columns: sand, bedrock (the model does not know it: counts as RF 1, high), gravel
    p = np.array([[0.7, 0.0, 0.3], [0.1, 0.0, 0.9], [0.2, 0.5, 0.3], [0.0, 0.0, 1.0]])
    out = uncertain_risk(TableModel(), p, CLASSES, [5.0, 5.0, 5.0, np.nan])
    np.testing.assert_allclose(out["expected_risk_factor"][:3], [0.7 * 0.8, 0.1 * 0.8, 0.2 * 0.8 + 0.5 * 1.0])
    np.testing.assert_allclose(out["p_high"][:3], [0.7, 0.1, 0.7])
    assert np.isnan(out["expected_risk_factor"][3]) and np.isnan(out["p_high"][3])  # no slope, no risk
    with pytest.raises(ValueError, match="expected \\(4, 3\\)"):
        uncertain_risk(TableModel(), p[:, :2], CLASSES, [5.0] * 4)


def test_big_cell_high_by_uncertainty_on_a_small_grid():
    """A 3x3 big grid over 3x3 sub-cells: every sub-cell is most likely
    gravel (low risk), but the centre's sub-cell is 45 % sand: at a level of
    0.4 that big cell is high, by uncertainty; at 0.5 it stays low."""
    from asas_torch.config import PipelineConfig

    labels = np.full((3, 3), 2)
    conf = np.full((3, 3), 0.9)
    slopes = np.full((3, 3), 10.0)
    prob = np.zeros((3, 3, 3))
    prob[..., 2] = 1.0
    prob[1, 1] = [0.45, 0.0, 0.55]
    for level, expect in ((0.4, True), (0.5, False)):
        cfg = PipelineConfig(big_grid=3, high_risk_probability=level)
        risk = compose_risk_map(labels, conf, slopes, CLASSES, TableModel(), cfg, probabilities=prob)
        assert risk.p_high[1, 1] == pytest.approx(0.45) and risk.expected_risk_factor[1, 1] == pytest.approx(0.36)
        assert risk.big_p_high[1, 1] == pytest.approx(0.45) and risk.big_p_high[0, 0] == 0.0
        assert bool(risk.big_high_by_uncertainty[1, 1]) is expect
        assert risk.big_risk_level[1, 1] == ("high" if expect else "low")
        assert (risk.big_risk_level.ravel()[[0, 1, 2, 3, 5, 6, 7, 8]] == "low").all()
        assert risk.big_records()[4]["high_by_uncertainty"] is expect


def test_library_classifier_probabilities_reach_the_risk_map(scene):
    from asas_torch.config import Config
    from asas_torch.pipeline.adapters import LibraryClassifier

    image, smap = scene
    lib = small_library(Config())
    result = RoverStep(LibraryClassifier(lib, Config()), HandModel(), Config())(image, slope_map=smap)
    risk = result.risk
    assert risk.p_high is not None and risk.p_high.shape == risk.labels.shape
    assert np.nanmin(risk.p_high) >= 0.0 and np.nanmax(risk.p_high) <= 1.0 + 1e-9
    # where a sub-cell is certainly of one terrain, P(high) is that terrain's 0/1 answer
    sure = risk.confidences == 1.0
    assert sure.any()
    assert np.allclose(risk.p_high[sure], (risk.risk_level[sure] == "high") | (risk.risk_level[sure] == "no data"))
