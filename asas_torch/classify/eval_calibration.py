"""Calibrated confidence in the evaluation harness: out-of-fold
probabilities of grouped inner folds of each training split fit the
temperature and isotonic calibrators (:func:`calibrate_split`); pooled ECE,
reliability bins, coverage-accuracy curves and the unknown threshold
(:func:`calibration_summary`)."""

from __future__ import annotations

import numpy as np
import torch

from .eval_methods import SplitData, method_probas
from .eval_setup import EvalSetup
from .selection import grouped_folds

__all__ = ["validation_folds", "calibrate_split", "calibration_summary"]


def validation_folds(cells, seed: int = 0, by: str = "scene", n_folds: int = 4):
    """Grouped inner folds of training cells whose out-of-fold predictions
    calibrate: ``by="sol-range"`` uses ``n_folds`` contiguous sol ranges
    (falling back to scenes when the cells have too few sols), ``"scene"``
    scene-grouped folds. Every training cell is a validation cell once, so
    the calibration set is as large and as varied as the training set."""
    from .selection import SolSplitError, sol_range_folds

    if by == "sol-range" and cells.sols is not None:
        try:
            return sol_range_folds(cells.sols, n_folds)[0]
        except SolSplitError:
            pass
    return grouped_folds(cells.groups, cells.labels, min(n_folds, len(set(cells.groups))), seed)


def calibrate_split(split: SplitData, setup: EvalSetup, seed: int, probas: dict) -> None:
    """Out-of-fold probabilities of the training cells (grouped inner
    folds, :func:`validation_folds`) fit the calibrators (temperature and
    isotonic); the methods refitted on all training cells give the test
    probabilities, to which both calibrators are applied; appended to
    ``probas``."""
    from .calibration import make_calibrator

    train_n, test_n, d_tr, d_te = split.train, split.test, split.d_train, split.d_test

    n_classes = len(setup.classes)
    if len(set(train_n.groups)) < 2 and train_n.sols is None:
        return  # nothing to hold out: no calibration for this split
    parts: dict = {}
    for fit_i, val_i in validation_folds(train_n, seed, setup.extra.get("_val_by", "scene")):
        fi, vi = torch.as_tensor(fit_i), torch.as_tensor(val_i)
        for name, (p, q) in method_probas(setup, train_n.subset(fi), d_tr[fi], train_n.subset(vi), d_tr[vi],
                                          n_classes, seed).items():
            parts.setdefault(name, []).append((p, q, train_n.labels[vi]))
    val = {n: tuple(torch.cat([x[j] for x in v]) for j in range(3)) for n, v in parts.items()}
    te = method_probas(setup, train_n, d_tr, test_n, d_te, n_classes, seed)
    y_te = test_n.labels
    for name, (pred, raw) in te.items():
        vpred, vraw, y_val = val[name]
        entry = probas.setdefault(name, {"y": [], "pred": [], "raw": [], "val_y": [], "val_pred": [], "val_raw": [],
                                         "temperature": [], "isotonic": [], "val_temperature": [],
                                         "val_isotonic": [], "params": []})
        entry["y"].append(y_te)
        entry["pred"].append(pred)
        entry["raw"].append(raw)
        entry["val_y"].append(y_val)
        entry["val_pred"].append(vpred)
        entry["val_raw"].append(vraw)
        params = {}
        for cal_name in ("temperature", "isotonic"):
            cal = make_calibrator(cal_name).fit(vraw.numpy(), y_val.numpy(), vpred.numpy())
            entry[cal_name].append(torch.as_tensor(cal.transform(raw.numpy(), pred.numpy())))
            entry[f"val_{cal_name}"].append(torch.as_tensor(cal.transform(vraw.numpy(), vpred.numpy())))
            params[cal_name] = cal.params()
        entry["params"].append(params)


def calibration_summary(probas: dict, setup: EvalSetup) -> dict:
    """Pooled ECE (15 equal-width bins) of raw, temperature- and
    isotonic-calibrated confidences per method, reliability bins, the
    validation and test coverage-accuracy curves and the chosen unknown
    threshold (on the validation cells, with ``setup.calibration``)."""
    from .calibration import (ECE_BINS, choose_unknown_threshold, coverage_accuracy_curve,
                              expected_calibration_error, reliability_bins)

    out = {}
    for name, e in probas.items():
        cat = {k: torch.cat(v) for k, v in e.items() if k != "params"}
        y, pred = cat["y"].numpy(), cat["pred"].numpy()
        m = {"bins": ECE_BINS, "calibrator": setup.calibration, "params": e["params"]}
        for kind in ("raw", "temperature", "isotonic"):
            m[f"ece_{kind}"] = expected_calibration_error(cat[kind].numpy(), y, ECE_BINS, pred)
            r = reliability_bins(cat[kind].numpy(), y, ECE_BINS, pred)
            m[f"reliability_{kind}"] = {k: [None if (isinstance(x, float) and np.isnan(x)) else x
                                            for x in np.asarray(v).tolist()] for k, v in r.items()}
        chosen = setup.calibration
        vcurve = coverage_accuracy_curve(cat[f"val_{chosen}"].numpy(), cat["val_y"].numpy(), pred=cat["val_pred"].numpy())
        tcurve = coverage_accuracy_curve(cat[chosen].numpy(), y, pred=pred)
        thr = choose_unknown_threshold(vcurve, setup.unknown_target)
        # What the chosen threshold gives on the test cells.
        i = int(np.argmin(np.abs(np.asarray(tcurve["threshold"]) - thr["threshold"])))
        thr["test_coverage"], thr["test_average"] = tcurve["coverage"][i], tcurve["average"][i]
        m.update({"coverage_val": vcurve, "coverage_test": tcurve, "unknown_threshold": thr})
        out[name] = m
    return out
