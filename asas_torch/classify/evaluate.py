"""The evaluation harness: train/test or grouped cross-validation of NN, k-NN,
k-NN + IT (fixed and adaptive) and SVM on labelled cells, written as
``metrics.json``, ``table.md`` (the shape of thesis tables 14-17), confusion
PNGs and TensorBoard logs.

Per split, in this order (so no test information reaches the library):

1. the reference mean intensity is the mean of the *training* cells;
2. with ``intensity_normalization == "image"`` every source image (the
   ``groups``: a manifest's ``scene``) of train and test is scaled so its
   cells' mean equals that reference (one factor per image, never per cell);
3. the descriptor is built and fitted on the training cells (textons learn
   their dictionary here), then describes both sets;
4. each method is fitted on the training descriptors / intensities and
   predicts the test cells.

Confusion matrices are summed over folds (pooled), so a class missing from
one fold's test scenes still gets one accuracy over all its cells.

The harness is in parts: :mod:`.eval_setup` (:class:`EvalSetup`, the method
names), :mod:`.eval_methods` (one split, every method), :mod:`.eval_calibration`
(calibrated confidence), :mod:`.eval_outputs` (metrics.json, tables, PNGs);
this module runs the protocols (train/test, grouped folds, the sol split) and
keeps every name importable from here.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch

from .eval_calibration import calibrate_split, calibration_summary, validation_folds
from .eval_methods import describe_cells, group_ids, library_loo_predictions, method_probas, normalise_cells, run_split
from .eval_outputs import markdown_table, write_outputs
from .eval_setup import ALL_METHODS, CALIBRATED_METHODS, REQUIRED_METHODS, EvalSetup
from .metrics import confusion_matrix, summarize
from .selection import grouped_folds

__all__ = ["EvalSetup", "evaluate", "cross_validate", "library_loo_predictions", "group_ids", "describe_cells",
           "write_outputs", "markdown_table", "ALL_METHODS", "REQUIRED_METHODS", "CALIBRATED_METHODS",
           "method_probas", "validation_folds", "calibration_summary"]


def evaluate(train, setup: EvalSetup, test=None, folds: int = 5, seed: int = 0, progress: bool | None = None,
             group_by: str = "scene", split: str | None = None, sol_cut: int | None = None,
             test_fraction: float = 0.3) -> dict:
    """Score every method of ``setup``; returns the metrics.json dict.

    Args:
        train: :class:`~asas_torch.data.cells.LabelledCells` (its ``groups``
            are the scenes).
        setup: :class:`EvalSetup`.
        test: held-out cells; None cross-validates ``train`` over ``folds``
            folds of whole groups.
        folds: number of grouped folds (without ``test``).
        seed: fold assignment seed.
        group_by: ``"scene"`` (StratifiedGroupKFold over panoramas) or
            ``"sol-range"`` (``folds`` contiguous sol ranges,
            :func:`~asas_torch.classify.selection.sol_range_folds`).
        split: ``"sol"``: one split of ``train``, earlier sols train, later
            sols test (cut at ``sol_cut``, else chosen by
            :func:`~asas_torch.classify.selection.sol_cut` for
            ``test_fraction``); overrides ``folds``/``group_by``.

    Returns:
        ``{"descriptor", "classes", "protocol", "methods": {name: summary}, ...}``
        (see :func:`~asas_torch.classify.metrics.summarize`).
    """
    from tqdm import tqdm

    classes = list(setup.classes)
    for name in setup.methods:
        if name not in ALL_METHODS:
            raise ValueError(f"methods: {name!r} is not one of {', '.join(ALL_METHODS)}")
    if list(train.classes) != classes:
        raise ValueError(f"train: classes {train.classes} differ from the requested {classes}")
    if test is not None and list(test.classes) != classes:
        raise ValueError(f"test: classes {test.classes} differ from the requested {classes}")
    timings: dict = {}
    conf = {m: np.zeros((len(classes), len(classes)), dtype=np.int64) for m in setup.methods}
    if group_by not in ("scene", "sol-range"):
        raise ValueError(f"group_by: {group_by!r} is not one of scene, sol-range")
    if split not in (None, "sol"):
        raise ValueError(f"split: {split!r} is not one of sol (or None)")
    if test is not None:
        splits = [(train, test)]
        index_pairs = [(None, None)]
        protocol = {"type": "train/test", "n_train": len(train), "n_test": len(test)}
    elif split == "sol":
        from .selection import sol_split

        tr, te, cut = sol_split(train.sols, train.labels, test_fraction, sol_cut)
        index_pairs = [(tr, te)]
        splits = [(train.subset(torch.as_tensor(tr)), train.subset(torch.as_tensor(te)))]
        sols = np.asarray(train.sols)
        protocol = {"type": "sol-split", "cut": cut, "train_sols": [int(sols[tr].min()), int(sols[tr].max())],
                    "test_sols": [int(sols[te].min()), int(sols[te].max())],
                    "n_train": len(tr), "n_test": len(te),
                    "train_counts": splits[0][0].counts(), "test_counts": splits[0][1].counts()}
    else:
        if group_by == "sol-range":
            from .selection import sol_range_folds

            pairs, ranges = sol_range_folds(train.sols, folds)
        else:
            pairs = grouped_folds(train.groups, train.labels, folds, seed)
        index_pairs = pairs
        splits = [(train.subset(torch.as_tensor(tr)), train.subset(torch.as_tensor(te))) for tr, te in pairs]
        protocol = {"type": "grouped-cv", "folds": folds, "group_by": group_by, "seed": seed,
                    "n_cells": len(train), "n_groups": len(set(train.groups))}
        if group_by == "sol-range":
            protocol["sol_ranges"] = [list(r) for r in ranges]
            protocol["fold_counts"] = [te_cells.counts() for _, te_cells in splits]
    cache = None
    if setup.homogeneous and (test is None):
        # Every fold scales each scene to its training reference mean r. For a
        # descriptor with D(a x) = a^p D(x) that multiplies all descriptors of
        # the fold by r^p and all intensities by r: k-NN rankings, the
        # standardised SVM and learned thresholds are unchanged, so one pass
        # on scenes normalised to mean 1 serves every fold exactly; only the
        # intensities (for fixed thresholds) are rescaled per fold.
        unit = normalise_cells(train, 1.0, setup.intensity_normalization)
        t0 = time.perf_counter()
        desc = setup.descriptor_factory()
        d_all = describe_cells(desc, unit.cells, setup.chunk_size)
        timings["describe_s"] = time.perf_counter() - t0
        timings["described"] = len(unit)
        cache = (d_all, unit.intensities)
    probas: dict = {}
    for (tr, te), (tr_idx, te_idx) in tqdm(list(zip(splits, index_pairs)), desc="eval splits",
                                         disable=None if progress is None else not progress):
        cached = None
        if cache is not None:
            ti, si = torch.as_tensor(tr_idx), torch.as_tensor(te_idx)
            cached = (cache[0][ti], cache[0][si], cache[1][ti], cache[1][si])
        setup.extra["_val_by"] = (setup.calibration_groups if setup.calibration_groups != "auto" else
                                  "sol-range" if (split == "sol" or group_by == "sol-range") else "scene")
        preds, split_data = run_split(tr, te, setup, seed, timings, cached)
        if setup.calibration != "none":
            calibrate_split(split_data, setup, seed, probas)
        for name, (yt, yp) in preds.items():
            conf[name] += confusion_matrix(yt, yp, len(classes))
    n_test = int(sum(len(te) for _, te in splits))
    methods = {}
    for name in setup.methods:
        secs = timings.get("predict_s", {}).get(name)
        methods[name] = summarize(conf[name], classes, secs)
    result = {
        "descriptor": setup.descriptor_name,
        "classes": classes,
        "protocol": protocol,
        "methods": methods,
        "k": setup.k,
        "knn_class_weight": setup.knn_class_weight or "none",
        "it_rules": [list(r) for r in setup.it_rules],
        "intensity_normalization": setup.intensity_normalization,
        "svm": {"kernel": setup.svm_kernel, "C": setup.svm_C},
        "descriptor_cells_per_s": (timings["described"] / timings["describe_s"]) if timings.get("describe_s") else None,
        "n_test_total": n_test,
    }
    if "thresholds" in timings:
        result["it_thresholds"] = timings["thresholds"]
    if "chosen_k" in timings:
        result["chosen_k"] = timings["chosen_k"]
    if "cnn_fit_s" in timings:
        result["cnn"] = {"epochs": setup.cnn_epochs, "fit_s": timings["cnn_fit_s"],
                         "flops_per_cell": timings["cnn_flops_per_cell"]}
    if probas:
        result["calibration"] = calibration_summary(probas, setup)
        result["calibration_groups"] = setup.extra.get("_val_by")
    result.update({k: v for k, v in setup.extra.items() if not k.startswith("_")})
    return result




def cross_validate(cells, descriptor_config, classes=None, methods=REQUIRED_METHODS, folds: int = 5, seed: int = 0,
                   k: int = 15, it_rules=(("gravel", "bedrock", None),), intensity_normalization: str = "none",
                   adaptive_rule: str = "loo", svm_kernel: str = "linear", svm_C: float = 3.0,
                   test=None, group_by: str = "scene", split: str | None = None, calibration: str = "none",
                   sol_cut: int | None = None, calibration_groups: str = "auto",
                   knn_class_weight: str | None = None) -> dict:
    """:func:`evaluate` for a descriptor config (dict or DescriptorConfig):
    the one-call form the sweep scripts use. HOG and GIST use the exact
    one-pass shortcut (``homogeneous``); textons are refitted per fold."""
    from asas_torch.descriptors.registry import build_descriptor

    cfg = dict(descriptor_config) if isinstance(descriptor_config, dict) else dataclasses.asdict(descriptor_config)
    setup = EvalSetup(
        descriptor_factory=lambda: build_descriptor(cfg), classes=list(classes or cells.classes), k=k,
        it_rules=it_rules, intensity_normalization=intensity_normalization, svm_kernel=svm_kernel, svm_C=svm_C,
        methods=methods, descriptor_name=cfg.get("name", ""), adaptive_rule=adaptive_rule,
        homogeneous=cfg.get("name") in ("hog", "gist"), calibration=calibration,
        calibration_groups=calibration_groups, knn_class_weight=knn_class_weight,
    )
    return evaluate(cells, setup, test=test, folds=folds, seed=seed, progress=False, group_by=group_by,
                    split=split, sol_cut=sol_cut)
