"""Typed configuration: YAML files in ``configs/`` loaded into dataclasses.

Every section is a dataclass whose defaults are the thesis's finalised choices
(or, where SPEC.md says so, the choice that measured best on real Mars cells).
Loading is strict: an unknown key or a value of the wrong type raises
:class:`ConfigError` naming the key and the file. Any field can be overridden
from the command line with ``--set section.field=value`` (the value is parsed
as YAML, so ``--set descriptor.scales=[1,2,4,6]`` works).

Sections are registered in :data:`SECTIONS`; each subsystem owns its own
dataclass here so that one file tells a reader every knob the system has.

Why one module of about 530 lines: the sections, the strict conversion and
the range checks are read together (a knob, its type and its allowed values),
and the loader needs every section; split, each half would import the other.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

import yaml

__all__ = [
    "ConfigError",
    "PreprocessConfig",
    "DescriptorConfig",
    "ClassifierConfig",
    "ITRule",
    "TrafficConfig",
    "PipelineConfig",
    "ReadConfig",
    "Config",
    "from_dict",
    "to_dict",
    "load_config",
    "apply_overrides",
    "validate",
]


class ConfigError(ValueError):
    """A configuration value is missing, unknown or of the wrong type."""


# --------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------


@dataclass
class PreprocessConfig:
    """Image preprocessing (thesis 3.1.1, SPEC.md section 1)."""

    #: Share of each image's upper part that is discarded (far field).
    far_field_fraction: float = 0.4
    #: Side of the square grid cells in pixels (50 for 500x500 JPL frames).
    cell_size: int = 50
    #: Intensity normalisation: "image" scales each whole image (or, for
    #: pre-cut cells, each source image named by a manifest) so its mean equals
    #: the library's reference mean; "none" leaves intensities as read.
    #: Default "none": on the real Mars cells (5-fold CV grouped by scene)
    #: per-image normalisation cost HOG k-NN 2.6 points and SVM 0.6
    #: (docs/results/sweep_defaults.md, docs/classification.md).
    intensity_normalization: Literal["image", "none"] = "none"


#: The default sigmas of HOG and GIST (``DescriptorConfig.scales``, and the
#: default of :func:`asas_torch.descriptors.hog` / ``gist``): chosen on the
#: sol-range split (issue 12). The thesis's 1, 2, 4, 6 scores 1.7 points
#: less with HOG there and on the later sols, and the same +-0.4 with GIST at
#: 1.25x GIST's cost.
DESCRIPTOR_SCALES = (1.0, 2.0, 4.0)


@dataclass
class DescriptorConfig:
    """Texture descriptor parameters (thesis 3.2); every tuned one is a field."""

    #: "fused": the descriptors named in ``parts``, concatenated with
    #: per-block scaling (asas_torch/descriptors/fused.py).
    name: Literal["hog", "gist", "textons", "fused"] = "hog"
    #: Sigmas of HOG and GIST (:data:`DESCRIPTOR_SCALES`).
    scales: list[float] = field(default_factory=lambda: list(DESCRIPTOR_SCALES))
    n_orientations: int = 8
    #: Rotational invariance for HOG and GIST: none / local / global.
    ri: Literal["none", "local", "global"] = "local"
    #: HOG histogram normalisation over the 32 bins.
    normalize: Literal["none", "l1", "l2"] = "none"
    #: HOG resize factor per scale: "1/sigma" (3.4.2) or "0.5/sigma" (3.2.2).
    resize: Literal["1/sigma", "0.5/sigma"] = "1/sigma"
    #: GIST Gabor wavelength: a fixed number of pixels or a multiple of sigma.
    wavelength: Literal["4", "8", "16", "2sigma", "4sigma"] = "2sigma"
    #: GIST Gabor window, in multiples of sigma (thesis: about 6 sigma).
    window: float = 6.0
    #: MR8 texton dictionary.
    n_textons: int = 32
    textons_pixels_per_cell: int = 100
    textons_scales: list[float] = field(default_factory=lambda: [1.0, 2.0, 4.0])
    seed: int = 0
    #: Cells per batch on the hot path (bounds memory at any archive size).
    chunk_size: int = 2048
    #: HOG magnitude per scale: "mean" divides each scale's 8 bins by its
    #: pixel count (resolution-independent); "sum" keeps the thesis's sums.
    hog_magnitude: Literal["mean", "sum"] = "mean"
    #: HOG mirror symmetry: each scale's bins averaged with their reflection
    #: (bin j with bin -j), which is the mean of the descriptors of the cell
    #: and of its mirror image, so a cell and its mirror image match. Chosen
    #: on the sol-range split (issue 12); libraries from before the field
    #: were built without it (False).
    hog_mirror: bool = True
    #: Convolution path for the filter banks: "auto" picks the fastest
    #: measured path (GIST: the banded CPU kernel of the separable Gabor
    #: rows/columns, their GEMM form off the CPU and under autograd; MR8:
    #: FFT), or force one ("separable" and "banded" apply to GIST only).
    conv: Literal["auto", "direct", "fft", "separable", "banded"] = "auto"
    #: Lloyd iterations (at most) for the texton k-means.
    kmeans_iters: int = 100
    #: The parts of a "fused" descriptor (ignored by the others).
    parts: list[str] = field(default_factory=lambda: ["hog", "gist", "textons"])


@dataclass
class ITRule:
    """Intensity thresholding rule: predicted ``source`` brighter than the
    threshold becomes ``target`` (thesis 3.3.1.1)."""

    source: str = "gravel"
    target: str = "bedrock"
    #: Fixed threshold in mean cell intensity (0..1); None means "learn it".
    threshold: float | None = None


@dataclass
class ClassifierConfig:
    """Nearest-neighbour classification (thesis 3.3)."""

    #: Neighbours of the k-NN. The thesis's 25 was arbitrary (its future
    #: work); 15 scored best in 5-fold CV grouped by scene on the Mars cells
    #: (docs/results/sweep_defaults.md); with issue 12's HOG (sigmas 1, 2, 4,
    #: mirror symmetry) the leave-sol-range-out CV chose 5 (79.4 % against
    #: 79.0 % for 15), and with class-balanced votes 19 (82.0 %; 11: 81.8,
    #: 5: 79.8; docs/results/sweep_defaults_sol_range.md).
    k: int = 19
    #: Weight of a neighbour's vote: "balanced" divides each class's votes by
    #: its share of the library (scikit-learn's n / (C n_c)), the decision
    #: for the per-class average accuracy; "none" counts every vote 1 (the
    #: thesis). Also for the adaptive IT's leave-one-scene-out predictions.
    #: Chosen on leave-sol-range-out CV (docs/results/sweep_defaults_sol_range.md).
    knn_class_weight: Literal["none", "balanced"] = "balanced"
    #: "fixed" uses each rule's threshold; "adaptive" learns thresholds from
    #: the library and re-learns them when it changes; "none" disables IT.
    intensity_thresholding: Literal["none", "fixed", "adaptive"] = "adaptive"
    it_rules: list[ITRule] = field(default_factory=lambda: [ITRule()])
    classes: list[str] = field(default_factory=lambda: ["sand", "bedrock", "gravel"])
    #: Query rows per cdist/topk chunk (bounds memory).
    chunk_size: int = 8192
    #: Per-class capacity of the exteroceptive FIFO library (0 = unbounded).
    fifo_capacity: int = 0
    #: How adaptive IT thresholds are learned from the library: "loo" (the
    #: threshold that maximises the library's own leave-one-scene-out
    #: per-class average accuracy) or "youden" (best intensity separation of
    #: the rule's two classes). See docs/classification.md.
    adaptive_rule: Literal["loo", "youden"] = "loo"
    #: Multi-class SVM (thesis future work) on standardised descriptors,
    #: chosen on leave-sol-range-out CV (docs/results/sweep_defaults_sol_range.md):
    #: with issue 12's HOG, linear, C = 0.3 (83.3 %) over rbf, C = 1 (82.8 %,
    #: the choice for the thesis's HOG).
    svm_kernel: Literal["rbf", "linear", "poly"] = "linear"
    svm_C: float = 0.3
    #: Calibration of predict_proba in ``asas eval`` (asas_torch/classify/calibration.py):
    #: isotonic measured the lowest ECE on the sol-range split (docs/results/calibration_sol_split.md).
    calibration: Literal["none", "temperature", "isotonic"] = "isotonic"


@dataclass
class TrafficConfig:
    """Online trafficability model (thesis chapter 4, SPEC.md section 2)."""

    terrains: list[str] = field(default_factory=lambda: ["bedrock", "gravel", "sand"])
    queue_size: int = 20
    high_slip_detection: bool = False
    #: "skip" drops samples with negative pitch; "abs" folds them.
    negative_pitch: Literal["skip", "abs"] = "skip"
    #: A sample above this slip (fraction) counts towards the risk factor.
    slip_threshold: float = 0.20
    #: Risk level: medium if risk factor >= rf_medium or expected slip >= es_medium;
    #: high if risk factor >= rf_high or expected slip > es_high (thesis 4.3.5).
    rf_medium: float = 0.05
    rf_high: float = 0.65
    es_medium: float = 0.20
    es_high: float = 0.50
    #: A bin is reliable with at least this share of N samples (thesis: N/4).
    reliable_fraction: float = 0.25
    #: High-slip detection: Welch t-test level and the least rise of the mean.
    hsd_alpha: float = 0.01
    hsd_min_increase: float = 0.10
    #: fsync the sample journal after every write (power-loss safe; slower).
    journal_fsync: bool = True


@dataclass
class PipelineConfig:
    """The whole rover step (SPEC.md section 3, docs/pipeline.md)."""

    #: Big cells per side of the big grid (the thesis GUI's 3x3 view); each
    #: big cell holds a near-equal block of the grid's sub-cells.
    big_grid: int = 3
    #: Confidence (share of the majority class among its sub-cells) under
    #: which a big cell is "unknown".
    unknown_threshold: float = 0.5
    #: Classifier confidence under which a single sub-cell is "unknown"
    #: (0 keeps every classified sub-cell).
    cell_unknown_threshold: float = 0.0
    #: How a per-pixel slope map becomes one slope per cell (and sub-cell
    #: slopes one slope per big cell): the mean, or the steepest value.
    slope_reduce: Literal["mean", "max"] = "mean"
    #: Pinhole camera for slope from a depth map: focal length in pixels
    #: (principal point at the image centre) ...
    camera_focal_px: float = 600.0
    #: ... and the optical axis's tilt below the horizon, in degrees.
    camera_tilt_deg: float = 30.0
    #: A drive-log row given by position joins the nearest place seen within
    #: this distance (metres); farther is "never seen".
    position_tolerance: float = 0.5
    #: Risk under uncertainty (docs/pipeline.md): with class probabilities,
    #: a cell or big cell is "high" when the probability that its risk is
    #: high, over the terrains it may be, exceeds this level.
    high_risk_probability: float = 0.5


@dataclass
class ReadConfig:
    """Image and PDS product reading (docs/data.md, "PDS products")."""

    #: How PDS products are mapped to [0, 1]: "auto" (the measured rule per
    #: product kind: products of more than 8 significant bits, float data and
    #: radiometrically scaled products (MSL RAD / RAS / ILT, MER FFL / EDN /
    #: EDR, 16-bit EDRs) get the per-product stretch below, 8-bit ones are
    #: divided by 255), "stretch" (every product) or "bits" (integers divided
    #: by 2**bits - 1, bits from SAMPLE_BIT_MASK else SAMPLE_BITS).
    pds_scaling: Literal["auto", "stretch", "bits"] = "auto"
    #: Robust stretch: these percentiles of a product's valid pixels map to
    #: 0 and 1 (measured on the real products against the 8-bit Mars scenes;
    #: scripts/measure_pds_stretch.py).
    stretch_percentiles: list[float] = field(default_factory=lambda: [1.0, 99.0])
    #: The grey levels those two percentiles map to (values beyond are
    #: clipped to [0, 1]).
    stretch_range: list[float] = field(default_factory=lambda: [0.0, 1.0])
    #: Largest image (lines x samples x bands) any reader decodes; larger
    #: files are refused before decoding (ImageReadError).
    max_pixels: int = 50_000_000


@dataclass
class Config:
    """The whole configuration."""

    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    descriptor: DescriptorConfig = field(default_factory=DescriptorConfig)
    classifier: ClassifierConfig = field(default_factory=ClassifierConfig)
    traffic: TrafficConfig = field(default_factory=TrafficConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    read: ReadConfig = field(default_factory=ReadConfig)
    seed: int = 0


# --------------------------------------------------------------------------
# Strict conversion between dicts and dataclasses
# --------------------------------------------------------------------------


def _type_name(tp: Any) -> str:
    if get_origin(tp) is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _convert(value: Any, tp: Any, where: str) -> Any:
    """Check ``value`` against the annotation ``tp``; return it converted."""
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin is Literal:
        allowed = get_args(tp)
        # YAML reads `4` as an int; Literal["4"] accepts it as the string.
        if value not in allowed and str(value) in allowed:
            value = str(value)
        if value not in allowed:
            raise ConfigError(f"{where}: {value!r} is not allowed; expected {_type_name(tp)}")
        return value
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{where}: {value!r} matches none of {tp}")
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {type(value).__name__} {value!r}")
        (item_tp, *_) = get_args(tp) or (Any,)
        return [_convert(v, item_tp, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {type(value).__name__}")
        _, val_tp = get_args(tp) or (Any, Any)
        return {k: _convert(v, val_tp, f"{where}.{k}") for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping for {tp.__name__}, got {type(value).__name__}")
        return _from_dict(tp, value, where)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if isinstance(tp, type) and not isinstance(value, tp):
        raise ConfigError(f"{where}: expected {_type_name(tp)}, got {value!r}")
    return value


def _from_dict(cls: type, data: dict, where: str) -> Any:
    hints = get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        keys = ", ".join(f"{where}.{k}" if where else k for k in unknown)
        raise ConfigError(f"{keys}: unknown key; allowed here: {', '.join(sorted(names))}")
    kwargs = {}
    for name, value in data.items():
        key = f"{where}.{name}" if where else name
        kwargs[name] = _convert(value, hints[name], key)
    return cls(**kwargs)


# --------------------------------------------------------------------------
# Value checks (the types are checked by _convert; these are the ranges)
# --------------------------------------------------------------------------


def _positive(v) -> bool:
    return v > 0


def _non_negative(v) -> bool:
    return v >= 0


def _fraction(v) -> bool:
    return 0.0 <= v <= 1.0


def _all_positive(v) -> bool:
    return len(v) > 0 and all(x > 0 for x in v)


def _distinct_names(v) -> bool:
    return len(v) > 0 and len(set(v)) == len(v) and all(isinstance(x, str) and x for x in v)


def _terrain_names(v) -> bool:
    from asas_torch.names import TERRAIN_NAME

    return _distinct_names(v) and all(TERRAIN_NAME.fullmatch(x) for x in v)


#: (section, field) -> (check, what the value must be).
_VALUE_RULES: dict[tuple[str, str], tuple[Any, str]] = {
    ("preprocess", "far_field_fraction"): (lambda v: 0.0 <= v < 1.0, "a fraction in [0, 1)"),
    ("preprocess", "cell_size"): (_positive, "a positive number of pixels"),
    ("descriptor", "scales"): (_all_positive, "a non-empty list of positive numbers"),
    ("descriptor", "n_orientations"): (_positive, "a positive integer"),
    ("descriptor", "window"): (_positive, "positive"),
    ("descriptor", "n_textons"): (_positive, "a positive integer"),
    ("descriptor", "textons_pixels_per_cell"): (_positive, "a positive integer"),
    ("descriptor", "textons_scales"): (_all_positive, "a non-empty list of positive numbers"),
    ("descriptor", "chunk_size"): (_positive, "a positive integer"),
    ("descriptor", "kmeans_iters"): (_positive, "a positive integer"),
    ("classifier", "k"): (_positive, "a positive integer"),
    ("classifier", "classes"): (_distinct_names, "a non-empty list of distinct names"),
    ("classifier", "chunk_size"): (_positive, "a positive integer"),
    ("classifier", "fifo_capacity"): (_non_negative, "an integer >= 0 (0: unbounded)"),
    ("classifier", "svm_C"): (_positive, "positive"),
    ("traffic", "terrains"): (_terrain_names, "a non-empty list of distinct names of letters, digits, '_' or '-'"),
    ("traffic", "queue_size"): (lambda v: v >= 4, "an integer >= 4"),
    ("traffic", "slip_threshold"): (_fraction, "a fraction in [0, 1]"),
    ("traffic", "rf_medium"): (_fraction, "a fraction in [0, 1]"),
    ("traffic", "rf_high"): (_fraction, "a fraction in [0, 1]"),
    ("traffic", "es_medium"): (_fraction, "a fraction in [0, 1]"),
    ("traffic", "es_high"): (_fraction, "a fraction in [0, 1]"),
    ("traffic", "reliable_fraction"): (_fraction, "a fraction in [0, 1]"),
    ("traffic", "hsd_alpha"): (_fraction, "a fraction in [0, 1]"),
    ("traffic", "hsd_min_increase"): (_fraction, "a fraction in [0, 1]"),
    ("pipeline", "big_grid"): (_positive, "a positive integer"),
    ("pipeline", "unknown_threshold"): (_fraction, "a fraction in [0, 1]"),
    ("pipeline", "cell_unknown_threshold"): (_fraction, "a fraction in [0, 1]"),
    ("pipeline", "camera_focal_px"): (_positive, "a positive number of pixels"),
    ("pipeline", "camera_tilt_deg"): (lambda v: -90.0 < v < 90.0, "an angle in (-90, 90) degrees"),
    ("pipeline", "position_tolerance"): (_non_negative, "a distance >= 0"),
    ("pipeline", "high_risk_probability"): (_fraction, "a fraction in [0, 1]"),
    ("read", "stretch_percentiles"): (
        lambda v: len(v) == 2 and 0.0 <= v[0] < v[1] <= 100.0,
        "two increasing percentiles in [0, 100]",
    ),
    ("read", "stretch_range"): (lambda v: len(v) == 2 and v[0] < v[1], "two increasing grey levels"),
    ("read", "max_pixels"): (_positive, "a positive number of pixels"),
}

_SECTION_NAMES = {
    PreprocessConfig: "preprocess",
    DescriptorConfig: "descriptor",
    ClassifierConfig: "classifier",
    TrafficConfig: "traffic",
    PipelineConfig: "pipeline",
    ReadConfig: "read",
}


def validate(obj: Any, where: str | None = None) -> Any:
    """Check the value ranges of a config (or one section); returns it.

    Raises:
        ConfigError: naming the field (``preprocess.cell_size``), the value
            and what it must be.
    """
    if isinstance(obj, Config):
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            if dataclasses.is_dataclass(value):
                validate(value, f.name)
        return obj
    section = where or _SECTION_NAMES.get(type(obj))
    if section is None:
        return obj
    for f in dataclasses.fields(obj):
        rule = _VALUE_RULES.get((section, f.name))
        if rule is None:
            continue
        value = getattr(obj, f.name)
        check, must = rule
        try:
            ok = bool(check(value))
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ConfigError(f"{section}.{f.name}: {value!r} is not allowed; expected {must}")
    if isinstance(obj, ClassifierConfig):
        for i, r in enumerate(obj.it_rules):
            if r.threshold is not None and not 0.0 <= r.threshold <= 1.0:
                raise ConfigError(
                    f"{section}.it_rules[{i}].threshold: {r.threshold!r} is not allowed; expected a mean "
                    "intensity in [0, 1] or null (learn it)"
                )
    return obj


def from_dict(cls: type, data: dict | None, source: str = "<dict>") -> Any:
    """Build the dataclass ``cls`` from ``data``, strictly.

    Raises:
        ConfigError: naming ``source`` (a file name) and the offending key.
    """
    data = data or {}
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: the top level must be a mapping, got {type(data).__name__}")
    try:
        return validate(_from_dict(cls, data, ""))
    except ConfigError as exc:
        raise ConfigError(f"{source}: {str(exc).lstrip(': ')}") from None


def to_dict(obj: Any) -> dict:
    """The plain-dict (YAML/JSON-ready) form of a config dataclass."""
    return dataclasses.asdict(obj)


def _set_path(data: dict, dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    node = data
    for part in parts[:-1]:
        nxt = node.setdefault(part, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"--set {dotted}: {part!r} is not a section")
        node = nxt
    node[parts[-1]] = value


def apply_overrides(data: dict, overrides: typing.Iterable[str]) -> dict:
    """Apply ``key.path=value`` strings (values parsed as YAML) to ``data``."""
    for item in overrides or ():
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. descriptor.ri=local")
        key, raw = item.split("=", 1)
        try:
            value = yaml.safe_load(raw) if raw.strip() else raw
        except yaml.YAMLError as exc:
            raise ConfigError(f"--set {key}: cannot parse {raw!r}: {exc}") from None
        _set_path(data, key.strip(), value)
    return data


def load_yaml(path: str | Path) -> dict:
    """Read a YAML mapping, with errors that name the file."""
    path = Path(path)
    if path.exists() and not path.is_file():
        raise ConfigError(f"{path}: is not a file (a folder?); a YAML config file was expected")
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise ConfigError(f"{path}:{line}: not UTF-8 text (byte 0x{raw[exc.start]:02x})") from None
    try:
        data = yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping")
    return data


def load_config(
    path: str | Path | None = None, overrides: typing.Iterable[str] = (), cls: type = Config
) -> Any:
    """Load ``path`` (YAML) into ``cls`` (default :class:`Config`), then apply
    ``--set`` style overrides. With no path, the defaults plus overrides."""
    data = load_yaml(path) if path is not None else {}
    source = str(path) if path is not None else "<defaults>"
    try:
        apply_overrides(data, overrides)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    return from_dict(cls, data, source)
