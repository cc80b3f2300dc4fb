"""Calibrated confidence: temperature and isotonic calibrators, the expected
calibration error, reliability diagrams and the coverage-accuracy curve that
chooses the "unknown" threshold.

Every classifier gives ``predict_proba`` (k-NN distance-weighted votes, SVM
softmax of decision values, CNN softmax). Those scores rank well but are not
probabilities. A calibrator is fitted on a *grouped validation split* (whole
scenes or sol ranges held out of the training cells, never test cells):

- :class:`TemperatureCalibrator`: ``softmax(log p / T)``, one parameter
  fitted by negative log-likelihood (Guo et al., "On calibration of modern
  neural networks", ICML 2017); keeps the ranking and the arg-max.
- :class:`IsotonicCalibrator`: the top-label confidence mapped through an
  isotonic (monotone) fit of correctness (Zadrozny and Elkan, KDD 2002);
  the rest of the mass is spread over the other classes in proportion to
  their raw scores, so the arg-max is kept whenever the calibrated
  confidence stays the largest.

The expected calibration error (ECE) uses the top-label confidence and
**15 equal-width bins** on [0, 1]: ``sum_b |B_b|/N * |acc(B_b) - conf(B_b)|``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

__all__ = [
    "expected_calibration_error",
    "reliability_bins",
    "TemperatureCalibrator",
    "IsotonicCalibrator",
    "CALIBRATORS",
    "make_calibrator",
    "coverage_accuracy_curve",
    "choose_unknown_threshold",
    "save_reliability_png",
    "save_coverage_png",
    "ECE_BINS",
]

#: Bins of the expected calibration error (equal width on [0, 1]).
ECE_BINS = 15
_EPS = 1e-6


def _np2(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    p = np.asarray(x, dtype=np.float64)
    if p.ndim != 2:
        raise ValueError(f"proba: expected a (N, C) matrix, got shape {p.shape}")
    return p


def _labels(y: Any, n: int) -> np.ndarray:
    if isinstance(y, torch.Tensor):
        y = y.detach().cpu().numpy()
    y = np.asarray(y).reshape(-1).astype(np.int64)
    if y.shape[0] != n:
        raise ValueError(f"y: {y.shape[0]} labels for {n} probability rows")
    return y


def _top(p: np.ndarray, pred: Any) -> np.ndarray:
    if pred is None:
        return p.argmax(1)
    if isinstance(pred, torch.Tensor):
        pred = pred.detach().cpu().numpy()
    pred = np.asarray(pred).reshape(-1).astype(np.int64)
    if pred.shape[0] != p.shape[0]:
        raise ValueError(f"pred: {pred.shape[0]} predictions for {p.shape[0]} probability rows")
    return pred


def reliability_bins(proba: Any, y: Any, n_bins: int = ECE_BINS, pred: Any = None) -> dict:
    """Per-bin mean confidence, accuracy and count of the top-label
    confidence (``n_bins`` equal-width bins on [0, 1]; a confidence of
    exactly 1 falls in the last bin). ``pred``: the method's predictions
    when they are not the arg-max of ``proba`` (k-NN majority vote against
    distance-weighted shares, IT); the confidence is then ``proba[pred]``.

    Returns:
        ``{"edges": (n_bins+1,), "confidence": (n_bins,), "accuracy":
        (n_bins,), "count": (n_bins,)}`` (NaN where a bin is empty).
    """
    p = _np2(proba)
    yy = _labels(y, p.shape[0])
    top = _top(p, pred)
    conf = p[np.arange(p.shape[0]), top]
    correct = (top == yy).astype(np.float64)
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    b = np.clip(np.digitize(conf, edges[1:-1], right=True), 0, n_bins - 1)
    count = np.bincount(b, minlength=n_bins).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        mconf = np.bincount(b, weights=conf, minlength=n_bins) / count
        macc = np.bincount(b, weights=correct, minlength=n_bins) / count
    return {"edges": edges, "confidence": mconf, "accuracy": macc, "count": count.astype(np.int64)}


def expected_calibration_error(proba: Any, y: Any, n_bins: int = ECE_BINS, pred: Any = None) -> float:
    """ECE of the top-label confidence over ``n_bins`` equal-width bins.

    Example:
        >>> expected_calibration_error([[0.9, 0.1], [0.9, 0.1]], [0, 1])  # 90 % sure, 50 % right
        0.4
    """
    r = reliability_bins(proba, y, n_bins, pred)
    n = r["count"].sum()
    if n == 0:
        return float("nan")
    keep = r["count"] > 0
    gap = np.abs(r["accuracy"][keep] - r["confidence"][keep])
    return float(round((r["count"][keep] * gap).sum() / n, 12))


class TemperatureCalibrator:
    """``softmax(log(p) / T)`` with ``T`` minimising the validation NLL.

    Args:
        bounds: search interval of ``log T``.

    Example:
        >>> p = np.array([[0.99, 0.01], [0.99, 0.01], [0.99, 0.01], [0.01, 0.99]])
        >>> cal = TemperatureCalibrator().fit(p, [0, 1, 0, 1])
        >>> bool(cal.temperature_ > 1)  # over-confident -> softened
        True
    """

    def __init__(self, bounds: tuple[float, float] = (-4.0, 4.0)):
        self.bounds = bounds

    @staticmethod
    def _scaled(logp: np.ndarray, t: float) -> np.ndarray:
        z = logp / t
        z = z - z.max(1, keepdims=True)
        e = np.exp(z)
        return e / e.sum(1, keepdims=True)

    def fit(self, proba: Any, y: Any, pred: Any = None) -> "TemperatureCalibrator":
        from scipy.optimize import minimize_scalar

        p = _np2(proba)
        yy = _labels(y, p.shape[0])
        logp = np.log(np.clip(p, _EPS, 1.0))

        def nll(log_t: float) -> float:
            q = self._scaled(logp, float(np.exp(log_t)))
            return float(-np.log(np.clip(q[np.arange(len(yy)), yy], 1e-12, 1.0)).mean())

        res = minimize_scalar(nll, bounds=self.bounds, method="bounded", options={"xatol": 1e-4})
        self.temperature_ = float(np.exp(res.x))
        return self

    def transform(self, proba: Any, pred: Any = None):
        if not hasattr(self, "temperature_"):
            raise RuntimeError("TemperatureCalibrator: call fit() first")
        p = _np2(proba)
        out = self._scaled(np.log(np.clip(p, _EPS, 1.0)), self.temperature_).astype(np.float32)
        return torch.from_numpy(out) if isinstance(proba, torch.Tensor) else out

    def params(self) -> dict:
        return {"temperature": self.temperature_}


class IsotonicCalibrator:
    """Top-label isotonic calibration (confidence -> P(correct), monotone).

    Example:
        >>> p = np.array([[0.6, 0.4]] * 4 + [[0.95, 0.05]] * 4)
        >>> cal = IsotonicCalibrator().fit(p, [0, 1, 0, 1, 0, 0, 0, 0])
        >>> np.round(cal.transform(p)[[0, 4], 0], 2).tolist()
        [0.5, 1.0]
    """

    def fit(self, proba: Any, y: Any, pred: Any = None) -> "IsotonicCalibrator":
        from sklearn.isotonic import IsotonicRegression

        p = _np2(proba)
        yy = _labels(y, p.shape[0])
        top = _top(p, pred)
        conf = p[np.arange(p.shape[0]), top]
        correct = (top == yy).astype(np.float64)
        self.model_ = IsotonicRegression(y_min=0.0, y_max=1.0, out_of_bounds="clip").fit(conf, correct)
        return self

    def transform(self, proba: Any, pred: Any = None):
        if not hasattr(self, "model_"):
            raise RuntimeError("IsotonicCalibrator: call fit() first")
        p = _np2(proba)
        n, c = p.shape
        top = _top(p, pred)
        conf = p[np.arange(n), top]
        new = np.clip(self.model_.predict(conf), 0.0, 1.0)
        rest = p.copy()
        rest[np.arange(n), top] = 0.0
        rs = rest.sum(1, keepdims=True)
        share = np.where(rs > 0, rest / np.where(rs > 0, rs, 1.0), 1.0 / max(c - 1, 1))
        share[np.arange(n), top] = 0.0
        out = share * (1.0 - new)[:, None]
        out[np.arange(n), top] = new
        out = out.astype(np.float32)
        return torch.from_numpy(out) if isinstance(proba, torch.Tensor) else out

    def params(self) -> dict:
        return {"n_thresholds": int(len(self.model_.X_thresholds_))}


class _Identity:
    def fit(self, proba, y, pred=None):
        return self

    def transform(self, proba, pred=None):
        return proba

    def params(self) -> dict:
        return {}


CALIBRATORS = {"none": _Identity, "temperature": TemperatureCalibrator, "isotonic": IsotonicCalibrator}


def make_calibrator(name: str):
    """A fresh calibrator by name (``none``, ``temperature``, ``isotonic``)."""
    if name not in CALIBRATORS:
        raise ValueError(f"calibration: {name!r} is not one of {', '.join(CALIBRATORS)}")
    return CALIBRATORS[name]()


def coverage_accuracy_curve(proba: Any, y: Any, thresholds: Any = None, pred: Any = None) -> dict:
    """Coverage and accuracy of the cells kept when every cell whose
    top-label confidence is below a threshold is called "unknown".

    Returns:
        ``{"threshold", "coverage", "accuracy", "average"}`` (lists; the
        average is the per-class average accuracy of the kept cells, the
        thesis's headline number; None where nothing is kept).
    """
    p = _np2(proba)
    yy = _labels(y, p.shape[0])
    pred = _top(p, pred)
    conf = p[np.arange(p.shape[0]), pred]
    thr = np.round(np.linspace(0.0, 0.99, 100), 4) if thresholds is None else np.asarray(thresholds, np.float64)
    cov, acc, avg = [], [], []
    classes = np.unique(yy)
    for t in thr:
        keep = conf >= t
        n = int(keep.sum())
        cov.append(n / max(len(yy), 1))
        if n == 0:
            acc.append(None)
            avg.append(None)
            continue
        ok = pred[keep] == yy[keep]
        acc.append(float(ok.mean()))
        per = [float(ok[yy[keep] == c].mean()) for c in classes if (yy[keep] == c).any()]
        avg.append(float(np.mean(per)))
    return {"threshold": [float(t) for t in thr], "coverage": cov, "accuracy": acc, "average": avg}


def choose_unknown_threshold(curve: dict, target_accuracy: float = 0.9, min_coverage: float = 0.5) -> dict:
    """The "unknown" threshold from a coverage-accuracy curve (of the
    *validation* cells): the smallest threshold whose kept cells reach
    ``target_accuracy`` per-class average accuracy while at least
    ``min_coverage`` of the cells are kept; if none does, the threshold of
    the best average among those keeping ``min_coverage``.

    Returns:
        ``{"threshold", "coverage", "average", "rule"}``.
    """
    rows = [(t, c, a) for t, c, a in zip(curve["threshold"], curve["coverage"], curve["average"])
            if a is not None and c >= min_coverage]
    if not rows:
        return {"threshold": 0.0, "coverage": 1.0, "average": None, "rule": "no threshold keeps enough cells"}
    hit = [r for r in rows if r[2] >= target_accuracy]
    if hit:
        t, c, a = min(hit, key=lambda r: r[0])
        rule = f"smallest threshold with average >= {target_accuracy:g} at coverage >= {min_coverage:g}"
    else:
        t, c, a = max(rows, key=lambda r: (r[2], -r[0]))
        rule = f"target {target_accuracy:g} not reached: best average at coverage >= {min_coverage:g}"
    return {"threshold": float(t), "coverage": float(c), "average": float(a), "rule": rule}


def save_reliability_png(path, bins_before: dict, bins_after: dict | None, title: str,
                         ece_before: float | None = None, ece_after: float | None = None) -> None:
    """Reliability diagram (accuracy against confidence per bin) before and
    after calibration, with the diagonal."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.2, 4.2))
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--", label="perfect")
    for bins, name, ece, colour in ((bins_before, "raw", ece_before, "tab:red"),
                                    (bins_after, "calibrated", ece_after, "tab:blue")):
        if bins is None:
            continue
        keep = np.asarray(bins["count"]) > 0
        lab = name if ece is None else f"{name} (ECE {ece:.3f})"
        ax.plot(np.asarray(bins["confidence"])[keep], np.asarray(bins["accuracy"])[keep], "o-", color=colour,
                ms=3, label=lab)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel(f"confidence ({len(bins_before['count'])} equal-width bins)")
    ax.set_ylabel("accuracy")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def save_coverage_png(path, curves: dict, title: str) -> None:
    """Per-class average accuracy of the kept cells against coverage, one
    line per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.8, 3.6))
    for name, c in curves.items():
        pts = [(cv, a) for cv, a in zip(c["coverage"], c["average"]) if a is not None]
        if pts:
            ax.plot(*zip(*pts), label=name, lw=1.2)
    ax.set_xlabel("coverage (share of cells not 'unknown')")
    ax.set_ylabel("average per-class accuracy of kept cells")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
