"""What raises accuracy on the honest (sol) splits? Issue 12's untried ideas,
each scored on leave-sol-range-out CV, the sol split and the panorama CV.

Data: the 2,976 labelled Mars cells of ``DATA/cells`` (sand, bedrock, gravel;
43 panoramas, the manifest's ``sol`` column); the 937 soil / big-rock cells
of the same folder are read too, but only for the per-panorama intensity
statistics of section 5 (they are never trained on or scored; the set is
still a label-selected sample of each panorama, not the whole image).

Protocols (the project's own folds, so every number is comparable with
``docs/results/features_sol_split.md``): ``sol-range`` =
:func:`~asas_torch.classify.selection.sol_range_folds` (5 contiguous sol
ranges), ``sol`` = :func:`~asas_torch.classify.selection.sol_split` (train on
sols before the cut, test on the rest, 30 % test), ``scene`` =
:func:`~asas_torch.classify.selection.grouped_folds` (5 folds of whole
panoramas, seed 0). Scores: pooled confusion over folds, per-class average
accuracy and the minimum class (:func:`~asas_torch.classify.metrics.summarize`).

Methods (the harness's settings, :mod:`asas_torch.classify.evaluate`): ``knn``
(k = 15, majority vote, :class:`~asas_torch.classify.knn.KNNClassifier`),
``knn_dw`` (votes weighted by 1 / distance, the classifier's
``proba_weights="distance"``), ``knn_it`` / ``knn_dw_it`` (adaptive IT
gravel->bedrock, ``loo`` rule learned from the training cells'
leave-one-scene-out k-NN predictions), ``knn_it_fixed`` (0.56, raw intensity
only), ``svm`` (RBF, C = 1, standardised, balanced:
:class:`~asas_torch.classify.svm.SVMClassifier`) and ``svm_it`` (+ adaptive
IT). Everything fitted (standardisation, PCA, Textons' dictionary, IT
thresholds) is fitted on the training cells of each fold only.

Sections: 1 histogram transforms of HOG for k-NN; 2 HOG parameters (each with
the raw histogram and the best section-1 transform on sol-range); 3
distance-weighted votes and k-NN on standardised fused descriptors; 4
test-time symmetry (the 8 rotations / flips of a cell); 5 the IT feature
(per-panorama normalised or ranked intensity); 6 SVM variants; 7
combinations. Descriptors are cached in ``--cache`` (npz per variant and, for
Textons, per fold). One thread throughout (``torch.set_num_threads(1)``);
the page ends with a describe-cost table (candidates alternated in one
process, best of 3 passes, ratio to the default HOG).

Longer than the usual module size: one self-contained experiment script
(variant table, fold loop, report) that nothing imports.

Usage:
    python scripts/eval_generalisation.py [--quick] [--data ../shared/data/mars] [--out docs/results]
    (``--quick``: sections 1 and 5 on HOG only, no chi-square, 1-2 min; prints, writes nothing)
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from asas_torch.classify.evaluate import library_loo_predictions  # noqa: E402
from asas_torch.classify.knn import KNNClassifier, vote  # noqa: E402
from asas_torch.classify.metrics import confusion_matrix, summarize  # noqa: E402
from asas_torch.classify.selection import grouped_folds, sol_range_folds, sol_split  # noqa: E402
from asas_torch.classify.svm import SVMClassifier  # noqa: E402
from asas_torch.classify.thresholding import IntensityThresholder  # noqa: E402

CLASSES = ["sand", "bedrock", "gravel"]
EXTRA = ["soil", "big_rock"]
K = 15
RULES = [(2, 1, None)]  # gravel -> bedrock (the default rule)
PROTOS = ("sol-range", "sol", "scene")
KNN_METHODS = ("knn", "knn_dw", "knn_it", "knn_dw_it", "knn_it_fixed")
SVM_METHODS = ("svm", "svm_it")
ALL_COLS = KNN_METHODS + SVM_METHODS


@dataclass
class Feat:
    """One fold's features: library ``tr`` (``tr_repeat`` stacked copies of
    the training cells), queries ``te`` (or ``te_views``: one matrix per view,
    votes summed), and ``blocks`` for the per-descriptor SVM vote."""

    tr: np.ndarray
    te: np.ndarray
    te_views: list | None = None
    tr_repeat: int = 1
    blocks: list | None = None


@dataclass
class Variant:
    section: str
    name: str
    features: Callable  # (ctx, proto, fold, tr, te) -> Feat
    methods: tuple = KNN_METHODS
    it: str = "raw"
    #: groups whose cells the adaptive IT's leave-out predictions skip:
    #: "scene" (the project's loo rule) or "sol-range" (4 contiguous sol
    #: ranges of the training cells; SVM+IT then uses the SVM's own
    #: out-of-range predictions).
    it_groups: str = "scene"
    metric: str = "euclid"
    svm: str = "project"  # project (standardised SVMClassifier) | direct (pre-scaled) | vote


# ----------------------------------------------------------------- descriptors
def _dihedral(cells: torch.Tensor, view: int) -> torch.Tensor:
    x = cells.flip(3) if view >= 4 else cells
    return torch.rot90(x, view % 4, dims=(2, 3))


def hog_count(cells, scales, n_orientations, ri="local", tau=0.5 / 255):
    """HOG with every pixel whose gradient exceeds ``tau`` voting 1 (a count,
    per scale divided by the pixel count) instead of its magnitude."""
    from asas_torch.descriptors.filters import resize_matrix
    from asas_torch.descriptors.hog import hog_scale_sizes
    from asas_torch.descriptors.rotation import rotate_invariant

    def grad(img):  # [-1 0 1] with replicated borders, as the HOG module's
        p = torch.nn.functional.pad(img[:, None], (1, 1, 1, 1), mode="replicate")[:, 0]
        return p[:, 1:-1, 2:] - p[:, 1:-1, :-2], p[:, 2:, 1:-1] - p[:, :-2, 1:-1]

    x = cells[:, 0].double()
    h, w = x.shape[-2:]
    hists, width = [], np.pi / n_orientations
    for mh, mw in zip(hog_scale_sizes(h, scales), hog_scale_sizes(w, scales)):
        s = x if (mh, mw) == (h, w) else (torch.from_numpy(resize_matrix(h, mh)) @ x
                                          @ torch.from_numpy(resize_matrix(w, mw)).T)
        dx, dy = grad(s)
        theta = torch.remainder(torch.atan2(dy, dx), np.pi).flatten(1)
        b = torch.floor(theta / width + 0.5).long() % n_orientations
        wgt = (torch.sqrt(dx * dx + dy * dy).flatten(1) > tau).double() / (mh * mw)
        hists.append(torch.zeros(x.shape[0], n_orientations, dtype=torch.float64).scatter_add_(1, b, wgt))
    return rotate_invariant(torch.stack(hists, 1), ri).flatten(1).float()


class Context:
    """Cells, folds, IT features and the descriptor cache."""

    def __init__(self, data: Path, cache: Path, protos):
        from asas_torch.data.cells import load_cell_folder

        every = load_cell_folder(data / "cells", classes=CLASSES + EXTRA)
        keep = every.labels < len(CLASSES)
        self.cells_all = every
        self.lc = every.subset(keep)
        self.lc.classes = list(CLASSES)
        self.cells = self.lc.cells
        self.y = self.lc.labels
        self.groups = list(self.lc.groups)
        self.n = len(self.lc)
        self.cache = cache
        cache.mkdir(parents=True, exist_ok=True)
        self.times: dict[str, float] = {}
        self.folds, self.protocol = {}, {}
        for p in protos:
            if p == "sol-range":
                f, ranges = sol_range_folds(self.lc.sols, 5)
                self.protocol[p] = {"sol_ranges": ranges}
            elif p == "sol":
                tr, te, cut = sol_split(self.lc.sols, self.y)
                f = [(tr, te)]
                self.protocol[p] = {"cut": cut}
            else:
                f = grouped_folds(self.groups, self.y, 5, 0)
            self.folds[p] = f
        self.it = self._it_features(every, keep.numpy())

    @staticmethod
    def _it_features(every, keep):
        """Cell intensity, raw and relative to its panorama (all five
        folders' cells of that panorama: unlabelled-looking statistics of
        the image the cell is cut from)."""
        inten = every.intensities.numpy().astype(np.float64)
        g = np.asarray(every.groups)
        feats = {k: np.zeros_like(inten) for k in ("pano_mean", "pano_median", "pano_rank", "pano_z")}
        for name in np.unique(g):
            m = g == name
            v = inten[m]
            feats["pano_mean"][m] = v / v.mean()
            feats["pano_median"][m] = v / np.median(v)
            order = np.argsort(np.argsort(v, kind="stable"), kind="stable")
            feats["pano_rank"][m] = (order + 0.5) / v.size
            feats["pano_z"][m] = (v - v.mean()) / max(v.std(), 1e-9)
        feats["raw"] = inten
        return {k: torch.as_tensor(v[keep], dtype=torch.float32) for k, v in feats.items()}

    def _cached(self, key: str, fn: Callable[[], np.ndarray]) -> np.ndarray:
        path = self.cache / f"{hashlib.md5(key.encode()).hexdigest()[:16]}.npz"
        if path.exists():
            z = np.load(path)
            self.times[key] = float(z["seconds"])
            return z["X"]
        t0 = time.perf_counter()
        with torch.no_grad():
            X = np.asarray(fn(), dtype=np.float32)
        self.times[key] = time.perf_counter() - t0
        np.savez(path, X=X, seconds=self.times[key], key=key)
        return X

    # Each returns (N, D) descriptors of all 2,976 cells (HOG, GIST learn nothing).
    def hog(self, view=None, **kw):
        from asas_torch.descriptors.hog import hog

        kw = {"scales": (1.0, 2.0, 4.0, 6.0), "n_orientations": 8, "ri": "local", "magnitude": "mean", **kw}
        count = kw.pop("count", False)
        key = "hog " + json.dumps(kw, sort_keys=True) + f" count={count} view={view}"

        def run():
            c = self.cells if view is None else _dihedral(self.cells, view)
            if count:
                return hog_count(c, kw["scales"], kw["n_orientations"], kw["ri"]).numpy()
            return torch.cat([hog(c[i:i + 2048], **kw) for i in range(0, self.n, 2048)]).numpy()
        return self._cached(key, run), key

    def gist(self):
        from asas_torch.descriptors.registry import build_descriptor

        d = build_descriptor({"name": "gist"})
        return self._cached("gist", lambda: torch.cat([d(self.cells[i:i + 512]) for i in range(0, self.n, 512)])
                            .numpy()), "gist"

    def textons(self, proto: str, fold: int, tr):
        from asas_torch.descriptors.registry import build_descriptor

        key = f"textons {proto} {fold}"

        def run():
            d = build_descriptor({"name": "textons"})
            d.fit(self.cells[torch.as_tensor(tr)])
            return torch.cat([d(self.cells[i:i + 512]) for i in range(0, self.n, 512)]).numpy()
        return self._cached(key, run), key


# ------------------------------------------------------------ fold transforms
def _zscore(tr, te):
    m, s = tr.mean(0), tr.std(0)
    inv = np.where(s > 1e-12, 1.0 / np.maximum(s, 1e-12), 0.0)
    return (tr - m) * inv, (te - m) * inv


def _pca_whiten(tr, te):
    m = tr.mean(0)
    ev, vec = np.linalg.eigh(np.cov((tr - m).T.astype(np.float64)))
    keep = ev > 1e-9 * ev.max()
    W = vec[:, keep] / np.sqrt(ev[keep])
    return ((tr - m) @ W).astype(np.float32), ((te - m) @ W).astype(np.float32)


def _per_scale(x, n_or, fn):
    s = x.reshape(x.shape[0], -1, n_or)
    return fn(s).reshape(x.shape[0], -1)


def _l1_scale(s):
    return s / np.maximum(s.sum(-1, keepdims=True), 1e-12)


def _l2(x):
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


#: name -> (train, test, n_orientations) -> (train, test); fitted on train only.
TRANSFORMS = {
    "raw": lambda a, b, n: (a, b),
    "sqrt": lambda a, b, n: (np.sqrt(a), np.sqrt(b)),
    "sqrt+l2 (Hellinger)": lambda a, b, n: (_l2(np.sqrt(a)), _l2(np.sqrt(b))),
    "l1 per scale+sqrt (RootSIFT)": lambda a, b, n: tuple(np.sqrt(_per_scale(x, n, _l1_scale)) for x in (a, b)),
    "log1p(x)": lambda a, b, n: (np.log1p(a), np.log1p(b)),
    "log1p(x/train mean)": lambda a, b, n: (np.log1p(a / a.mean()), np.log1p(b / a.mean())),
    "z-score": lambda a, b, n: _zscore(a, b),
    "PCA-whiten": lambda a, b, n: _pca_whiten(a, b),
    "sqrt+z-score": lambda a, b, n: _zscore(np.sqrt(a), np.sqrt(b)),
}


def _blocks(parts_tr, parts_te):
    """Fused-descriptor scaling (:class:`~asas_torch.descriptors.fused.Fused`):
    each dimension z-scored on train, each block divided by sqrt(its dim)."""
    out_tr, out_te = [], []
    for a, b in zip(parts_tr, parts_te):
        za, zb = _zscore(a, b)
        out_tr.append(za / np.sqrt(a.shape[1]))
        out_te.append(zb / np.sqrt(a.shape[1]))
    return np.concatenate(out_tr, 1), np.concatenate(out_te, 1)


def hog_feat(transform="raw", **kw):
    def f(ctx, proto, fold, tr, te):
        X, _ = ctx.hog(**kw)
        a, b = TRANSFORMS[transform](X[tr], X[te], kw.get("n_orientations", 8))
        return Feat(a, b)
    return f


def fused_feat(parts, hog_transform="raw", hog_weight=1.0):
    def f(ctx, proto, fold, tr, te):
        ptr, pte = [], []
        for p in parts:
            X = (ctx.hog()[0] if p == "hog" else ctx.gist()[0] if p == "gist" else ctx.textons(proto, fold, tr)[0])
            if p == "hog" and hog_transform == "sqrt":
                X = np.sqrt(X)
            ptr.append(X[tr])
            pte.append(X[te])
        a, b = _blocks(ptr, pte)
        if hog_weight != 1.0:
            a[:, :32] *= hog_weight
            b[:, :32] *= hog_weight
        return Feat(a, b, blocks=list(zip(ptr, pte)))
    return f


def symmetry_feat(mode, transform="raw", ri="local", views=tuple(range(8)), **kw):
    """``mean``: the descriptor averaged over the 8 views, train and test;
    ``vote``: library of originals, each test view votes; ``augment``: the
    8 views of every training cell in the library, test originals."""
    def f(ctx, proto, fold, tr, te):
        views_ = [ctx.hog(view=v, ri=ri, **kw)[0] for v in views]
        tf = TRANSFORMS[transform]
        if mode == "mean":
            X = np.mean(views_, 0)
            a, b = tf(X[tr], X[te], 8)
            return Feat(a, b)
        if mode == "vote":
            outs = [tf(views_[0][tr], V[te], 8) for V in views_]
            return Feat(outs[0][0], outs[0][1], te_views=[o[1] for o in outs])
        lib = np.concatenate([V[tr] for V in views_])
        a, b = tf(lib, views_[0][te], 8)
        return Feat(a, b, tr_repeat=len(views_))
    return f


# ----------------------------------------------------------------- classifiers
def chi2_neighbors(q, lib, k, q_groups=None, l_groups=None, chunk=256):
    """k nearest by chi-square distance sum (a - b)^2 / (a + b); rows of the
    same group excluded when groups are given (leave-one-scene-out)."""
    q, lib = torch.as_tensor(q, dtype=torch.float64), torch.as_tensor(lib, dtype=torch.float64)
    out = []
    for s in range(0, q.shape[0], chunk):
        a = q[s:s + chunk, None, :]
        num, den = (a - lib[None]) ** 2, a + lib[None]
        d = torch.where(den > 0, num / den.clamp_min(1e-300), torch.zeros_like(num)).sum(-1)
        if q_groups is not None:
            d[q_groups[s:s + chunk, None] == l_groups[None]] = float("inf")
        out.append(d.topk(k, 1, largest=False).indices)
    return torch.cat(out)


def inner_sol_ranges(ctx: Context, tr) -> np.ndarray:
    """Each training cell's inner range: 4 contiguous sol ranges of the
    training cells (:func:`~asas_torch.classify.selection.sol_range_folds`)."""
    folds, _ = sol_range_folds([ctx.lc.sols[j] for j in tr], 4)
    g = np.empty(len(tr), dtype=np.int64)
    for i, (_, te) in enumerate(folds):
        g[te] = i
    return g


def predict_fold(ctx: Context, v: Variant, f: Feat, tr, te, secs: dict) -> dict:
    from asas_torch.classify.evaluate import group_ids

    r = f.tr_repeat
    y_tr = ctx.y[torch.as_tensor(np.tile(tr, r))]
    g_tr = [ctx.groups[j] for j in np.tile(tr, r)] if v.it_groups == "scene" else list(
        np.tile(inner_sol_ranges(ctx, tr), r))
    feat = ctx.it[v.it]
    i_tr, i_te = feat[torch.as_tensor(np.tile(tr, r))], feat[torch.as_tensor(te)]
    Xtr, Xte = torch.as_tensor(f.tr), torch.as_tensor(f.te)
    out, loo = {}, None
    need_loo = any(m.endswith("_it") for m in v.methods)

    def adaptive(pred):
        it = IntensityThresholder(RULES, "adaptive", "loo").fit(i_tr, y_tr, loo)
        return it.transform(torch.as_tensor(pred), i_te)

    if set(v.methods) & set(KNN_METHODS):
        t0 = time.perf_counter()
        if v.metric == "chi2":
            pred = vote(y_tr[chi2_neighbors(Xte, Xtr, K)], 3)[0]
            if need_loo:
                gid = group_ids(g_tr)
                loo = vote(y_tr[chi2_neighbors(Xtr, Xtr, K, gid, gid)], 3)[0]
        else:
            clf = KNNClassifier(K).fit(Xtr, y_tr, 3)
            if f.te_views is None:
                pred = clf.predict(Xte)
            else:
                share = sum(clf.predict_proba(torch.as_tensor(V)) for V in f.te_views)
                pred = share.argmax(1)
        secs["knn"] = secs.get("knn", 0.0) + time.perf_counter() - t0
        if need_loo and loo is None:
            loo = library_loo_predictions(Xtr, y_tr, g_tr, K, 3)
        out["knn"] = pred
        if "knn_it" in v.methods:
            out["knn_it"] = adaptive(pred)
        if "knn_it_fixed" in v.methods and v.it == "raw":
            out["knn_it_fixed"] = IntensityThresholder(RULES, "fixed").fit(i_tr, y_tr).transform(pred, i_te)
        if "knn_dw" in v.methods and v.metric == "euclid" and f.te_views is None:
            dw = KNNClassifier(K, proba_weights="distance").fit(Xtr, y_tr, 3).predict_proba(Xte).argmax(1)
            out["knn_dw"] = dw
            if "knn_dw_it" in v.methods:
                out["knn_dw_it"] = adaptive(dw)
    if set(v.methods) & set(SVM_METHODS):
        if loo is None and "svm_it" in v.methods:
            loo = library_loo_predictions(Xtr, y_tr, g_tr, K, 3)
        t0 = time.perf_counter()
        if v.svm == "vote":
            proba = sum(SVMClassifier("rbf", 1.0).fit(a, y_tr, 3).predict_proba(b) for a, b in f.blocks)
            pred = torch.as_tensor(np.asarray(proba).argmax(1))
        elif v.svm == "direct":
            from sklearn.svm import SVC

            m = SVC(kernel="rbf", C=1.0, gamma="scale", class_weight="balanced", decision_function_shape="ovr")
            pred = torch.as_tensor(m.fit(f.tr, y_tr.numpy()).predict(f.te))
        else:
            pred = torch.as_tensor(SVMClassifier("rbf", 1.0).fit(Xtr, y_tr, 3).predict(Xte))
        secs["svm"] = secs.get("svm", 0.0) + time.perf_counter() - t0
        out["svm"] = pred
        if "svm_it" in v.methods:
            if v.it_groups == "sol-range" and v.svm == "project":
                loo = torch.zeros_like(y_tr)
                g = np.asarray(g_tr)
                for gi in np.unique(g):
                    m = torch.as_tensor(g == gi)
                    fit = SVMClassifier("rbf", 1.0).fit(Xtr[~m], y_tr[~m], 3)
                    loo[m] = torch.as_tensor(fit.predict(Xtr[m]))
            out["svm_it"] = adaptive(pred)
    return {m: p for m, p in out.items() if m in v.methods}


def run_variant(ctx: Context, v: Variant) -> dict:
    res = {}
    for proto, folds in ctx.folds.items():
        conf = {m: np.zeros((3, 3), dtype=np.int64) for m in ALL_COLS}
        secs: dict = {}
        t0 = time.perf_counter()
        for i, (tr, te) in enumerate(folds):
            f = v.features(ctx, proto, i, tr, te)
            for m, p in predict_fold(ctx, v, f, tr, te, secs).items():
                conf[m] += confusion_matrix(ctx.y[torch.as_tensor(te)], p, 3)
        n_te = sum(len(te) for _, te in folds)
        ms = {m: summarize(c, CLASSES) for m, c in conf.items() if c.sum()}
        res[proto] = {"methods": ms, "wall_s": time.perf_counter() - t0,
                      "knn_cells_per_s": n_te / secs["knn"] if secs.get("knn") else None,
                      "svm_cells_per_s": n_te / secs["svm"] if secs.get("svm") else None}
    return res


# ------------------------------------------------------------------- variants
def variants(best_t: str | None, quick: bool):
    """The sweep, section by section; ``best_t`` (the best section-1
    transform on sol-range k-NN+IT) is only known after section 1."""
    if best_t is None:
        v = [Variant("1 HOG transforms (k-NN)", t, hog_feat(t)) for t in TRANSFORMS]
        if not quick:  # about 2 min: the explicit distance is not a matrix product
            v.append(Variant("1 HOG transforms (k-NN)", "chi-square distance (explicit)", hog_feat("raw"),
                             metric="chi2", methods=("knn", "knn_it", "knn_it_fixed")))
        return v
    out = []
    ts = ["raw"] + ([best_t] if best_t != "raw" else [])
    it_methods = ("knn", "knn_it", "knn_dw", "knn_dw_it", "svm", "svm_it")
    for t in ts:
        for it in ("raw", "pano_mean", "pano_median", "pano_rank", "pano_z"):
            out.append(Variant("5 IT feature", f"hog {t}, IT on {it}", hog_feat(t), methods=it_methods, it=it))
        for it in ("raw", "pano_mean"):
            out.append(Variant("5 IT feature", f"hog {t}, IT on {it}, threshold from leave-sol-range-out",
                               hog_feat(t), methods=it_methods, it=it, it_groups="sol-range"))
    if quick:
        return out
    params = [("6 orientations", {"n_orientations": 6}), ("9 orientations", {"n_orientations": 9}),
              ("12 orientations", {"n_orientations": 12}), ("18 orientations", {"n_orientations": 18}),
              ("scales 1,2,4", {"scales": (1.0, 2.0, 4.0)}), ("scales 2,4,6", {"scales": (2.0, 4.0, 6.0)}),
              ("scales 1,2,4,6,8", {"scales": (1.0, 2.0, 4.0, 6.0, 8.0)}),
              ("scales 1,2,3,4,6", {"scales": (1.0, 2.0, 3.0, 4.0, 6.0)}),
              ("scales 1,1.5,2,3,4,6", {"scales": (1.0, 1.5, 2.0, 3.0, 4.0, 6.0)}),
              ("scales 1,2,4,6,8,12", {"scales": (1.0, 2.0, 4.0, 6.0, 8.0, 12.0)}),
              ("ri none", {"ri": "none"}), ("ri global", {"ri": "global"}), ("magnitude sum", {"magnitude": "sum"}),
              ("count (not magnitude)", {"count": True})]
    for label, kw in params:
        for t in ts:
            out.append(Variant("2 HOG parameters (k-NN)", f"{label}, {t}", hog_feat(t, **kw)))
    for parts in (["hog", "textons"], ["hog", "gist"], ["hog", "gist", "textons"]):
        for ht in ["raw"] + (["sqrt"] if best_t != "raw" else []):
            out.append(Variant("3 fused, standardised per block (k-NN)", f"{'+'.join(parts)} (hog {ht})",
                               fused_feat(parts, ht), methods=("knn", "knn_dw", "knn_it", "knn_dw_it")))
    for mode in ("mean", "vote", "augment"):
        for t in ts:
            out.append(Variant("4 test-time symmetry (k-NN)", f"8 views {mode}, {t}", symmetry_feat(mode, t),
                               methods=("knn", "knn_it", "knn_dw", "knn_dw_it")))
    for t in ts:
        out.append(Variant("4 test-time symmetry (k-NN)", f"2 views mean (cell + mirror), {t}",
                           symmetry_feat("mean", t, views=(0, 4)), methods=("knn", "knn_it", "knn_dw", "knn_dw_it")))
    out.append(Variant("4 test-time symmetry (k-NN)", "8 views mean, ri none, raw", symmetry_feat("mean", ri="none"),
                       methods=("knn", "knn_it", "knn_dw", "knn_dw_it")))
    S = "6 SVM variants"
    for t in ("raw", "sqrt", "log1p(x/train mean)", "l1 per scale+sqrt (RootSIFT)"):
        out.append(Variant(S, f"hog {t}", hog_feat(t), methods=SVM_METHODS))
    for parts in (["hog", "textons"], ["hog", "gist", "textons"]):
        for ht in ("raw", "sqrt"):
            out.append(Variant(S, f"{'+'.join(parts)} standardised (hog {ht})", fused_feat(parts, ht),
                               methods=SVM_METHODS))
            out.append(Variant(S, f"{'+'.join(parts)} per-block scaled, HOG block x2 (hog {ht})",
                               fused_feat(parts, ht, 2.0), methods=SVM_METHODS, svm="direct"))
    for parts in (["hog", "textons"], ["hog", "gist", "textons"]):
        out.append(Variant(S, f"vote of per-descriptor SVMs {'+'.join(parts)}", fused_feat(parts), methods=("svm",),
                           svm="vote"))
    return out + combinations()


def combinations():
    """Section 7: the sections' winners together (chosen from a first run
    of sections 1-6 on sol-range; see the report)."""
    S, s124 = "7 combinations", {"scales": (1.0, 2.0, 4.0)}
    knn = ("knn", "knn_it", "knn_dw", "knn_dw_it")
    out = []
    for g in ("scene", "sol-range"):
        tag = "" if g == "scene" else ", IT threshold from leave-sol-range-out"
        out += [Variant(S, f"scales 1,2,4, z-score, 8 views mean{tag}", symmetry_feat("mean", "z-score", **s124),
                        methods=knn, it_groups=g),
                Variant(S, f"scales 1,2,4, z-score, 8 views vote{tag}", symmetry_feat("vote", "z-score", **s124),
                        methods=("knn", "knn_it"), it_groups=g)]
    for t in ("raw", "z-score"):
        out.append(Variant(S, f"scales 1,2,4, {t}, 2 views mean (cell + mirror)",
                           symmetry_feat("mean", t, views=(0, 4), **s124), methods=knn + ("knn_it_fixed",)))
    out += [Variant(S, "8 views mean, z-score, IT threshold from leave-sol-range-out", symmetry_feat("mean", "z-score"),
                    methods=knn, it_groups="sol-range"),
            Variant(S, "scales 1,2,4, z-score, IT threshold from leave-sol-range-out", hog_feat("z-score", **s124),
                    methods=knn, it_groups="sol-range"),
            Variant(S, "SVM hog, IT threshold from SVM leave-sol-range-out", hog_feat("raw"), methods=SVM_METHODS,
                    it_groups="sol-range"),
            Variant(S, "SVM hog+textons, IT threshold from SVM leave-sol-range-out", fused_feat(["hog", "textons"]),
                    methods=SVM_METHODS, it_groups="sol-range"),
            Variant(S, "SVM hog scales 1,2,4", hog_feat("raw", **s124), methods=SVM_METHODS),
            Variant(S, "SVM hog 8 views mean", symmetry_feat("mean"), methods=SVM_METHODS),
            Variant(S, "SVM hog scales 1,2,4, 8 views mean, IT threshold from SVM leave-sol-range-out",
                    symmetry_feat("mean", **s124), methods=SVM_METHODS, it_groups="sol-range")]
    return out


# --------------------------------------------------------------------- report
def pct(x):
    return "-" if x is None else f"{100 * x:.1f}"


def cell(ms, m):
    return f"{pct(ms[m]['average'])} ({pct(ms[m]['minimum'])})" if m in ms else "-"


def report(ctx: Context, results: dict, order: list, best_t: str, total_s: float) -> str:
    lc = ctx.lc
    p = ctx.protocol
    md = ["# Generalisation ideas on the sol splits (issue 12)", "",
          f"{ctx.n} Mars cells ({', '.join(f'{c} {n}' for c, n in lc.counts().items())}), "
          f"{len(set(ctx.groups))} panoramas. Pooled per-class average accuracy (%), minimum class in brackets. "
          "`sol-range`: 5-fold leave-sol-range-out CV (test sols " +
          ", ".join(f"{a}-{b}" for a, b in p.get("sol-range", {}).get("sol_ranges", [])) + "); "
          f"`sol`: train on sols before {p.get('sol', {}).get('cut')}, test on the rest; `scene`: 5-fold CV grouped "
          "by panorama. k = 15, IT gravel->bedrock (adaptive `loo`; `knn_it_fixed` 0.56 on raw intensity), SVM "
          "rbf C = 1 standardised, balanced. Everything learned is fitted on each fold's training cells. "
          "k-NN / SVM cells/s: prediction rate on sol-range (k-NN includes any test views; single timings on "
          "a shared, loaded machine, so only large ratios mean anything); describe costs are in the speed "
          "table at the end. "
          f"Best section-1 transform on sol-range k-NN+IT: **{best_t}**. "
          f"Command: `python scripts/eval_generalisation.py` ({total_s / 60:.0f} min, one thread).", ""]
    sections: dict = {}
    for key in order:
        sections.setdefault(results[key]["section"], []).append(key)
    for sec, keys in sorted(sections.items()):
        cols = [m for m in ALL_COLS if any(m in results[k]["sol-range"]["methods"] for k in keys)]
        md += [f"## {sec}", "", "| variant | protocol | " + " | ".join(cols) + " | k-NN cells/s | "
               "SVM cells/s |", "|---|---|" + "---|" * (len(cols) + 2)]
        for k in keys:
            r = results[k]
            for proto in PROTOS:
                if proto not in r:
                    continue
                ms = r[proto]["methods"]
                rate = lambda x: "-" if x is None else f"{x:,.0f}"  # noqa: E731
                extra = (f" | {rate(r[proto]['knn_cells_per_s'])} | "
                         f"{rate(r[proto]['svm_cells_per_s'])}") if proto == "sol-range" else " | | "
                md.append(f"| {r['name']} | {proto} | " + " | ".join(cell(ms, m) for m in cols) + extra + " |")
        md.append("")
    md += targets(results, order)
    md += ["## Ranking by sol-range (every variant's best method there)", "",
           "| variant | method | sol-range | sol | scene |", "|---|---|---|---|---|"]
    rows = []
    for k in order:
        r = results[k]
        ms = r["sol-range"]["methods"]
        m = max(ms, key=lambda x: ms[x]["average"])
        rows.append((ms[m]["average"], r, m))
    for _, r, m in sorted(rows, key=lambda t: -t[0]):
        md.append(f"| {r['section'][:1]} {r['name']} | {m} | " + " | ".join(
            cell(r[p]["methods"], m) if p in r else "-" for p in PROTOS) + " |")
    return "\n".join(md) + "\n"


def speed_section(ctx: Context, reps: int = 3) -> list:
    """Describe rate of the descriptors the variants need, one thread, the
    candidates alternated ``reps`` times in this process (best pass kept)."""
    from asas_torch.descriptors.hog import hog
    from asas_torch.descriptors.registry import build_descriptor

    s124 = (1.0, 2.0, 4.0)
    tex = build_descriptor({"name": "textons"}).fit(ctx.cells)
    gist = build_descriptor({"name": "gist"})
    cands = {"hog (default: scales 1,2,4,6, 8 orientations)": lambda c: hog(c),
             "hog scales 1,2,4": lambda c: hog(c, s124),
             "hog scales 1,2,4, 2 views mean (cell + mirror)": lambda c: (hog(c, s124) + hog(c.flip(3), s124)) / 2,
             "hog 8 views mean": lambda c: sum(hog(_dihedral(c, v)) for v in range(8)) / 8,
             "hog 12 orientations": lambda c: hog(c, n_orientations=12),
             "hog count (not magnitude)": lambda c: hog_count(c, (1.0, 2.0, 4.0, 6.0), 8),
             "gist": gist, "textons (describe only, dictionary fitted once)": tex}
    best = {k: float("inf") for k in cands}
    with torch.no_grad():
        for k, fn in cands.items():  # warm-up (kernels compile on first use)
            fn(ctx.cells[:64])
        for _ in range(reps):
            for k, fn in cands.items():
                t0 = time.perf_counter()
                for i in range(0, ctx.n, 512):
                    fn(ctx.cells[i:i + 512])
                best[k] = min(best[k], time.perf_counter() - t0)
    base = best[next(iter(cands))]
    md = ["## Describe cost", "", f"One thread, {ctx.n} cells in batches of 512, best of {reps} alternated passes; "
          "ratio = time / default HOG's time.", "", "| descriptor | cells/s | time ratio |", "|---|---|---|"]
    md += [f"| {k} | {ctx.n / t:,.0f} | {t / base:.2f} |" for k, t in best.items()]
    return md + [""]


def targets(results: dict, order: list) -> list:
    """Issue 12's two targets against the best sol-range numbers."""
    def best(keys, methods):
        cand = [(results[k]["sol-range"]["methods"][m]["average"], k, m) for k in keys for m in methods
                if m in results[k]["sol-range"]["methods"]]
        _, k, m = max(cand)
        r = results[k]
        return f"{r['name']}` ({m}): " + ", ".join(f"{p} {cell(r[p]['methods'], m)}" for p in PROTOS if p in r)

    hog_keys = [k for k in order if k[0] in "12457" and "textons" not in k and "gist" not in k]
    return ["## Issue 12 targets (sol-range, pooled per-class average, minimum class in brackets)", "",
            "- HOG k-NN+IT at or above 81 %: best is `" + best(hog_keys, ("knn_it", "knn_dw_it")) + ".",
            "- Best method at or above 88 % with its minimum class at or above 80 %: best is `"
            + best(order, ALL_COLS) + ".", ""]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "mars"))
    ap.add_argument("--out", default=str(ROOT / "docs" / "results"))
    ap.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "asas_generalisation_cache"))
    ap.add_argument("--quick", action="store_true", help="sections 1 and 5 (HOG only); prints, writes nothing")
    ap.add_argument("--protos", default=",".join(PROTOS), help="comma-separated subset of " + ", ".join(PROTOS))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    t_start = time.perf_counter()
    ctx = Context(Path(args.data), Path(args.cache), args.protos.split(","))
    KNNClassifier(K).fit(torch.rand(500, 8), torch.randint(0, 3, (500,)), 3).predict(torch.rand(600, 8))  # JIT
    results, order = {}, []

    def run(vs):
        for v in vs:
            key = f"{v.section}|{v.name}"
            t0 = time.perf_counter()
            results[key] = {"section": v.section, "name": v.name, **run_variant(ctx, v)}
            order.append(key)
            print(f"[{time.perf_counter() - t0:5.1f} s] {key}: " + "; ".join(
                f"{p} " + ", ".join(f"{m} {pct(s['average'])}" for m, s in results[key][p]["methods"].items())
                for p in PROTOS if p in results[key]), flush=True)

    run(variants(None, args.quick))
    s1 = [k for k in order if k.startswith("1 ") and "chi-square" not in k]
    best_t = max(s1, key=lambda k: results[k]["sol-range"]["methods"]["knn_it"]["average"]).split("|")[1]
    run(variants(best_t, args.quick))
    md = report(ctx, results, order, best_t, time.perf_counter() - t_start)
    if not args.quick:
        md += "\n" + "\n".join(speed_section(ctx))
    if args.quick:
        print(md)
        return 0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "generalisation_ideas.json").write_text(json.dumps(
        {"best_transform": best_t, "protocols": ctx.protocol, "results": results}, default=int))
    (out / "generalisation_ideas.md").write_text(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
