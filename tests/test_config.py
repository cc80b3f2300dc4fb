"""Config loading: defaults, strict validation, --set overrides."""

from pathlib import Path

import pytest

from asas_torch.config import (
    ClassifierConfig,
    Config,
    ConfigError,
    DescriptorConfig,
    apply_overrides,
    from_dict,
    load_config,
    to_dict,
)

ROOT = Path(__file__).resolve().parents[1]


def test_defaults_are_the_thesis_choices():
    cfg = Config()
    assert cfg.preprocess.far_field_fraction == 0.4
    assert cfg.preprocess.cell_size == 50
    # sigmas and mirror symmetry: chosen on the sol-range split (issue 12,
    # docs/results/generalisation_ideas.md), not the thesis's 1, 2, 4, 6.
    assert cfg.descriptor.scales == [1.0, 2.0, 4.0] and cfg.descriptor.hog_mirror is True
    assert cfg.descriptor.n_orientations == 8
    assert cfg.descriptor.ri == "local"
    # k and intensity normalisation: chosen by grouped CV on the Mars cells
    # (docs/results/sweep_defaults.md), not the thesis's 25 / per-image.
    # k and the vote weighting: re-chosen on the sol-range split (issue 12,
    # docs/results/sweep_defaults_sol_range.md), not the thesis's plain vote.
    assert cfg.classifier.k == 19 and cfg.classifier.knn_class_weight == "balanced"
    assert cfg.preprocess.intensity_normalization == "none"
    assert cfg.traffic.queue_size == 20
    assert cfg.pipeline.big_grid == 3


def test_default_yaml_equals_dataclass_defaults():
    assert to_dict(load_config(ROOT / "configs" / "default.yaml")) == to_dict(Config())


def test_default_yaml_lists_every_field():
    import yaml

    listed = yaml.safe_load((ROOT / "configs" / "default.yaml").read_text())
    for section, fields in to_dict(Config()).items():
        if isinstance(fields, dict):
            assert sorted(listed[section]) == sorted(fields), section
        else:
            assert section in listed


def test_round_trip_through_dict():
    cfg = Config()
    assert from_dict(Config, to_dict(cfg)) == cfg


def test_unknown_key_names_key_and_file(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("descriptor:\n  scalez: [1, 2]\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    msg = str(err.value)
    assert "bad.yaml" in msg and "descriptor.scalez" in msg and "scales" in msg


def test_wrong_type_names_key_and_file(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("classifier:\n  k: twenty\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml: classifier\.k: expected an integer"):
        load_config(path)


def test_bool_is_not_an_int():
    with pytest.raises(ConfigError, match="k: expected an integer"):
        from_dict(ClassifierConfig, {"k": True})


def test_literal_lists_allowed_values():
    with pytest.raises(ConfigError) as err:
        from_dict(DescriptorConfig, {"ri": "sideways"})
    assert "'none'" in str(err.value) and "'local'" in str(err.value) and "'global'" in str(err.value)


def test_numeric_literal_from_yaml_int():
    assert from_dict(DescriptorConfig, {"wavelength": 8}).wavelength == "8"


def test_int_promoted_to_float_in_lists():
    cfg = from_dict(DescriptorConfig, {"scales": [1, 2, 4]})
    assert cfg.scales == [1.0, 2.0, 4.0] and all(isinstance(s, float) for s in cfg.scales)


def test_nested_dataclass_list():
    cfg = from_dict(ClassifierConfig, {"it_rules": [{"source": "sand", "target": "bedrock", "threshold": 0.6}]})
    assert cfg.it_rules[0].source == "sand" and cfg.it_rules[0].threshold == 0.6
    with pytest.raises(ConfigError, match=r"it_rules\[0\]\.threshold"):
        from_dict(ClassifierConfig, {"it_rules": [{"threshold": "high"}]})


def test_overrides_parse_yaml_values():
    cfg = load_config(None, ["descriptor.scales=[0.5,1,1.5,2]", "descriptor.ri=global", "classifier.k=1"])
    assert cfg.descriptor.scales == [0.5, 1.0, 1.5, 2.0]
    assert cfg.descriptor.ri == "global"
    assert cfg.classifier.k == 1


def test_override_errors():
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        apply_overrides({}, ["descriptor.ri"])
    with pytest.raises(ConfigError, match="unknown key"):
        load_config(None, ["descriptor.nope=1"])


def test_missing_file():
    with pytest.raises(ConfigError, match="not found"):
        load_config("no/such/config.yaml")
