"""Intensity thresholding (IT, thesis 3.3.1.1 and 3.4.1).

A rule "predicted ``source`` with intensity above ``t`` becomes ``target``"
corrects texture confusions between a dark and a bright class (JPL: gravel ->
bedrock; CSA: sand -> bedrock). Intensity is a cell's mean grey value after
intensity normalisation, in [0, 1].

Thresholds are either fixed (the thesis's hard-coded values, mapped to our
scale: the thesis's "total intensity" is the sum of a cell's [0, 1] pixel
values, so 1400 over a 50x50 JPL cell is a mean of 0.56 and 5000 over a
100x100 CSA cell a mean of 0.50), or adaptive: learned from the library's own
cells and re-learned whenever the library changes (the thesis's proposed
improvement).

Adaptive rules. ``loo`` (the default, chosen by grouped cross-validation on
the real Mars cells; docs/classification.md): the threshold that maximises the
library's own per-class average accuracy when the rule is applied to its
leave-one-scene-out k-NN predictions. Only cells predicted ``source`` move;
moving a true ``target`` cell gains ``1 / n_target``, moving a true ``source``
cell loses ``1 / n_source`` (so both classes weigh equally, as in the
thesis's average). The best prefix of the cells sorted by decreasing
intensity sets ``t`` (midway to the next cell); no positive gain disables the
rule (``t = inf``). This is the thesis's reading of its figure 3-19 made
exact: a threshold above which the texture classifier's ``source`` calls are
more often wrong than right.

``youden``: among the library cells of ``source`` and
``target``, the threshold ``t`` that maximises

    J(t) = P(target cell > t) - P(source cell > t)

(Youden's J of "brighter than t" as a detector of the target class; it weighs
both classes equally whatever their counts, as the per-class-average score
does). ``t`` is placed midway between the two neighbouring sorted
intensities. If no ``t`` gives ``J > 0`` (the target class is not brighter),
the rule is disabled (``t = inf``).
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch

__all__ = ["learn_threshold", "learn_threshold_from_predictions", "ADAPTIVE_RULES", "apply_rules", "relabel_probabilities",
           "IntensityThresholder", "THESIS_JPL_THRESHOLD", "THESIS_CSA_THRESHOLD"]

#: The thesis's hard-coded thresholds on our scale (mean cell intensity):
#: JPL gravel -> bedrock, 1400 / (50 * 50); CSA sand -> bedrock, 5000 / (100 * 100).
THESIS_JPL_THRESHOLD = 1400.0 / 2500.0
THESIS_CSA_THRESHOLD = 5000.0 / 10000.0


def learn_threshold(intensities: Any, labels: Any, source: int, target: int) -> float:
    """Youden-optimal threshold separating ``source`` (below) from ``target`` (above).

    Args:
        intensities: ``(N,)`` cell intensities.
        labels: ``(N,)`` class indices.
        source, target: class indices of the rule.

    Returns:
        The threshold, or ``inf`` when either class is absent or the target is
        not brighter than the source at any threshold.

    Example:
        >>> learn_threshold([0.2, 0.3, 0.7, 0.8], [0, 0, 1, 1], source=0, target=1)
        0.5
    """
    x = torch.as_tensor(np.asarray(intensities), dtype=torch.float64).reshape(-1)
    y = torch.as_tensor(np.asarray(labels), dtype=torch.int64).reshape(-1)
    if x.shape != y.shape:
        raise ValueError(f"labels: {y.numel()} labels for {x.numel()} intensities")
    xs, xt = x[y == source], x[y == target]
    if xs.numel() == 0 or xt.numel() == 0:
        return float("inf")
    values = torch.cat([xs, xt])
    is_target = torch.cat([torch.zeros(xs.numel()), torch.ones(xt.numel())]).to(torch.float64)
    order = torch.argsort(values)
    v, w = values[order], is_target[order]
    # Thresholds between consecutive distinct values; "above t" = after position i.
    above_t = (xt.numel() - torch.cumsum(w, 0)) / xt.numel()
    above_s = (xs.numel() - torch.cumsum(1 - w, 0)) / xs.numel()
    j = above_t - above_s
    valid = torch.ones_like(j, dtype=torch.bool)
    valid[:-1] = v[1:] > v[:-1]  # only cut between distinct values
    valid[-1] = False  # "everything below": never useful
    j = torch.where(valid, j, torch.full_like(j, -1.0))
    i = int(torch.argmax(j))
    if float(j[i]) <= 0:
        return float("inf")
    return float((v[i] + v[i + 1]) / 2)


def learn_threshold_from_predictions(
    intensities: Any, labels: Any, predicted: Any, source: int, target: int, n_classes: int | None = None
) -> float:
    """The ``loo`` adaptive threshold (see the module docstring).

    Args:
        intensities, labels: ``(N,)`` the library's cells.
        predicted: ``(N,)`` their leave-one-out predictions.
        source, target: class indices of the rule.

    Returns:
        The threshold maximising the per-class average accuracy gain, or
        ``inf`` when no threshold gains.

    Example:
        >>> # cells predicted 0 (source): two bright true-1s, one dark true-0
        >>> learn_threshold_from_predictions([0.9, 0.8, 0.3], [1, 1, 0], [0, 0, 0], 0, 1)
        0.55
    """
    x = torch.as_tensor(np.asarray(intensities), dtype=torch.float64).reshape(-1)
    y = torch.as_tensor(np.asarray(labels), dtype=torch.int64).reshape(-1)
    p = torch.as_tensor(np.asarray(predicted), dtype=torch.int64).reshape(-1)
    if not (x.shape == y.shape == p.shape):
        raise ValueError(f"predicted: {p.numel()} predictions, {y.numel()} labels, {x.numel()} intensities")
    n_s, n_t = int((y == source).sum()), int((y == target).sum())
    sel = p == source
    if n_s == 0 or n_t == 0 or not bool(sel.any()):
        return float("inf")
    xs, ys = x[sel], y[sel]
    order = torch.argsort(xs, descending=True)
    xs, ys = xs[order], ys[order]
    gain = torch.where(ys == target, 1.0 / n_t, torch.where(ys == source, -1.0 / n_s, 0.0)).to(torch.float64)
    cum = torch.cumsum(gain, 0)
    # Cut only between distinct values (below position i+1 in the sort).
    valid = torch.ones_like(cum, dtype=torch.bool)
    valid[:-1] = xs[1:] < xs[:-1]
    cum = torch.where(valid, cum, torch.full_like(cum, -1.0))
    i = int(torch.argmax(cum))
    if float(cum[i]) <= 1e-12:
        return float("inf")
    below = float(xs[i + 1]) if i + 1 < xs.numel() else float(xs[i]) - 1e-3
    return float((float(xs[i]) + below) / 2)


ADAPTIVE_RULES = ("loo", "youden")


def apply_rules(
    predictions: torch.Tensor, intensities: torch.Tensor, rules: Sequence[tuple[int, int, float]]
) -> torch.Tensor:
    """Apply IT rules ``(source, target, threshold)`` to predictions.

    All rules look at the original predictions (no chaining): a cell
    re-labelled by one rule is not seen by another.

    Returns:
        ``(M,)`` new predictions.

    Example:
        >>> apply_rules(torch.tensor([2, 2, 0]), torch.tensor([0.7, 0.4, 0.9]), [(2, 1, 0.56)]).tolist()
        [1, 2, 0]
    """
    pred = torch.as_tensor(predictions)
    inten = torch.as_tensor(intensities, dtype=torch.float32).reshape(-1)
    if inten.shape[0] != pred.shape[0]:
        raise ValueError(f"intensities: {inten.shape[0]} values for {pred.shape[0]} predictions")
    out = pred.clone()
    for source, target, t in rules:
        if t is None or not np.isfinite(t):
            continue
        out[(pred == source) & (inten > t)] = target
    return out


def relabel_probabilities(proba: torch.Tensor, before: torch.Tensor, after: torch.Tensor) -> torch.Tensor:
    """Class probabilities after IT: where a rule moved a cell from class s
    to t, the two probabilities swap, so the IT label carries what the
    texture vote gave s (the confidence :meth:`IntensityThresholder.transform`
    leaves with the label) and the rows still sum to 1."""
    p = proba.clone()
    rows = (before != after).nonzero().flatten()
    if rows.numel():
        s, t = before[rows], after[rows]
        ps, pt = p[rows, s].clone(), p[rows, t].clone()
        p[rows, s], p[rows, t] = pt, ps
    return p


class IntensityThresholder:
    """IT rules with fixed or library-learned thresholds (estimator style).

    Args:
        rules: ``(source, target, threshold)`` triples of class indices; the
            threshold is used in ``fixed`` mode (None there means the
            thesis's JPL value, :data:`THESIS_JPL_THRESHOLD` = 0.56).
        mode: ``"fixed"``, ``"adaptive"`` (learn every threshold in ``fit``)
            or ``"none"``.
        adaptive_rule: ``"loo"`` (needs ``predicted`` in ``fit``) or ``"youden"``.

    Attributes:
        thresholds_: the threshold of each rule after ``fit``.

    Example:
        >>> it = IntensityThresholder([(0, 1, None)], mode="adaptive", adaptive_rule="youden")
        >>> it.fit(torch.tensor([0.2, 0.3, 0.7, 0.8]), torch.tensor([0, 0, 1, 1])).thresholds_
        [0.5]
    """

    MODES = ("none", "fixed", "adaptive")

    def __init__(self, rules: Sequence[tuple[int, int, float | None]], mode: str = "adaptive",
                 adaptive_rule: str = "youden"):
        self.rules = list(rules)
        self.mode = mode
        self.adaptive_rule = adaptive_rule

    def fit(self, intensities: Any, labels: Any, predicted: Any = None) -> "IntensityThresholder":
        """Learn (adaptive) or set (fixed) the thresholds.

        Args:
            intensities, labels: ``(N,)`` the library's cells.
            predicted: ``(N,)`` their leave-one-out predictions (``loo`` rule).
        """
        if self.mode not in self.MODES:
            raise ValueError(f"intensity_thresholding: {self.mode!r} is not one of {', '.join(self.MODES)}")
        if self.adaptive_rule not in ADAPTIVE_RULES:
            raise ValueError(f"adaptive_rule: {self.adaptive_rule!r} is not one of {', '.join(ADAPTIVE_RULES)}")
        if self.mode == "adaptive" and self.adaptive_rule == "loo":
            if predicted is None:
                raise ValueError("IntensityThresholder.fit: the 'loo' rule needs the library's leave-one-out predictions")
            self.thresholds_ = [
                learn_threshold_from_predictions(intensities, labels, predicted, s, t) for s, t, _ in self.rules
            ]
        elif self.mode == "adaptive":
            self.thresholds_ = [learn_threshold(intensities, labels, s, t) for s, t, _ in self.rules]
        elif self.mode == "fixed":
            self.thresholds_ = [THESIS_JPL_THRESHOLD if th is None else float(th) for _, _, th in self.rules]
        else:
            self.thresholds_ = [float("inf")] * len(self.rules)
        return self

    def transform(self, predictions: torch.Tensor, intensities: torch.Tensor) -> torch.Tensor:
        """Predictions after the rules."""
        if not hasattr(self, "thresholds_"):
            raise RuntimeError("IntensityThresholder: call fit() first")
        rules = [(s, t, th) for (s, t, _), th in zip(self.rules, self.thresholds_)]
        return apply_rules(predictions, intensities, rules)
