"""Screen rotation-invariant uniform LBP histograms as a new ensemble member (issue 12).

The ensembles of ``scripts/eval_ensemble.py`` end about a point short of the
target (sol-range per-class average >= 88 %, every class >= 80 %), and what
they lack is a member that is right where the CNN and the HOG methods are
both wrong (docs/classification.md). Local binary patterns (T. Ojala,
M. Pietikainen, T. Maenpaa, "Multiresolution gray-scale and rotation
invariant texture classification with local binary patterns", IEEE PAMI 24
(2002) 971-987) describe micro-texture in a way neither HOG nor the CNN
does: invariant to any monotonic grey-level change (exactly where the
samples fall on pixels; to increasing affine changes where, as at these
radii, most are interpolated) and to rotation. This screens them.

Descriptor: scikit-image's ``local_binary_pattern(method="uniform")`` (the
rotation-invariant uniform patterns, ``P + 2`` codes) of each cell as 8-bit
grey (``rint(255 x)``) at ``(P, R)`` = (8, 1), (16, 2), (24, 3), ``R``
border pixels cropped, as a histogram that sums to 1. Feature sets: each
radius alone, the three concatenated (``multi``), and ``multi`` + the three
``log(1 + VAR_P,R)`` contrast maps as 16-bin histograms whose bin edges are
quantiles of the fold's training cells' pixels (every 7th). Classifiers,
fitted on each fold's training cells only, on standardised features: the
RBF SVM (``gamma="scale"``, class-balanced, Platt probabilities,
``random_state=0``) with C = 1 and C = 10, and for ``multi`` and
``multi + VAR`` with C chosen from 0.3, 1, 3, 10 by the pooled per-class
average over 4 leave-sol-range-out folds of the training cells; k-NN
(k = 19, distance-weighted). Each LBP member is scored alone and as an
equal-weight mean of probabilities with the cached members of
``scripts/eval_ensemble.py`` (CNN x3 seeds with and without TTA, SVM(hog),
k-NN+IT(hog): nothing of theirs is retrained), with the errors' overlap
(phi) and an oracle (weights chosen on the test cells: an upper bound, not a
result).

Protocols: those of ``scripts/eval_ensemble.py`` (the same folds of the
same cells, so its cached test probabilities line up cell for cell; the
cached labels are checked against the folds): ``sol-range`` (the 5 folds of
``asas eval --folds 5 --group-by sol-range``) and ``sol`` (``asas eval
--split sol``). Unless ``--no-verify``, the cached SVM(hog) is refitted on
the first fold of each protocol and compared with its cache cell by cell.

Usage:
    python scripts/eval_ensemble.py               # first: the cached members in runs/ensemble/
    python scripts/screen_lbp.py                  # fit what is not cached, measure speed, write the page (~1 min, 1 thread)
    python scripts/screen_lbp.py --report         # the page from the cache only
    python scripts/screen_lbp.py --quick          # 2 feature sets, 1 fold, a sixth of the cells: runs/lbp/quick

Writes ``runs/lbp/<protocol>/fold<i>/<member>.npz`` (test probabilities,
predictions, the SVM's C) and ``test.npz`` (the test cells: labels, scenes,
sols, positions in the ``runs/ensemble`` fold), ``runs/lbp/run.json``,
``speed.json`` and ``verify.json`` (``runs/`` is git-ignored), and
``docs/results/lbp_screen.md`` and ``.json`` (``--quick``: all under
``runs/lbp/quick``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

import eval_ensemble as ee  # noqa: E402
from asas_torch.classify.metrics import confusion_matrix, summarize  # noqa: E402
from asas_torch.classify.selection import sol_range_folds  # noqa: E402
from asas_torch.data.cells import LabelledCells  # noqa: E402
from asas_torch.data.dataset import CellFolder  # noqa: E402
from asas_torch.machine import cpu_name  # noqa: E402

CLASSES = ee.CLASSES
PROTOCOLS = ee.PROTOCOLS
N_FOLDS = ee.N_FOLDS
#: ``(P, R)``: sampling points and radius of each LBP operator.
RADII = ((8, 1), (16, 2), (24, 3))
VAR_BINS = 16
#: Every how many-th training pixel the VAR bin edges are taken from.
VAR_PIXEL_STEP = 7
#: Feature sets: name -> label.
FEATURES = {"u8_1": "LBP 8,1", "u16_2": "LBP 16,2", "u24_3": "LBP 24,3", "u_multi": "LBP multi",
            "u_var_multi": "LBP+VAR multi"}
FIXED_C = (1.0, 10.0)
INNER_C = (0.3, 1.0, 3.0, 10.0)
INNER_FOLDS = 4
INNER_C_FEATURES = ("u_multi", "u_var_multi")
KNN_K = 19
#: Cached members of scripts/eval_ensemble.py scored beside the LBP members.
REFERENCE = ("cnn_seeds", "cnn_seeds_tta", "svm_hog", "knn_it_hog")
REFERENCE_ENSEMBLES = [("cnn_seeds", "svm_hog"), ("cnn_seeds_tta", "svm_hog"), ("cnn_seeds_tta", "svm_hog", "knn_it_hog")]
#: Each LBP member is added to each of these.
WITH_LBP = [("cnn_seeds", "svm_hog"), ("cnn_seeds_tta", "svm_hog"), ("cnn_seeds",), ("cnn_seeds_tta",),
            ("cnn_seeds_tta", "svm_hog", "knn_it_hog")]
#: Error overlap of each LBP member (and of the HOG references) with these.
OVERLAP_WITH = ("cnn_seeds", "cnn_seeds_tta", "svm_hog")
OVERLAP_REFERENCE = ("svm_hog", "knn_it_hog")
#: Oracle: the best weights of ORACLE_BASE (+ one LBP member) on the test cells.
ORACLE_BASE = ("cnn_seeds", "svm_hog")
ORACLE_LBP = ("lbpsvm_u_multi_C10", "lbpsvm_u24_3_C10", "lbpknn_u24_3", "lbpsvm_u16_2_C10")
#: The site where the ensembles fail (docs/classification.md): its bedrock cells.
SCENE, SCENE_CLASS = "401_1", "bedrock"
TARGET_AVERAGE, TARGET_MINIMUM = 0.88, 0.80
QUICK_FEATURES = ("u8_1", "u_var_multi")
#: --quick keeps every QUICK_STEP[0]-th training and QUICK_STEP[1]-th test cell of the first fold.
QUICK_STEP = (6, 4)
SPEED_CELLS, SPEED_REPEATS = 500, 3


# --- descriptor ---------------------------------------------------------------------------------------------------

def to_uint8(cells: torch.Tensor) -> np.ndarray:
    """``(N, H, W)`` 8-bit grey of ``(N, 1, H, W)`` cells in [0, 1]."""
    return np.rint(np.asarray(cells[:, 0]) * 255).astype(np.uint8)


def uniform_codes(img8: np.ndarray, p: int, r: int) -> np.ndarray:
    """Rotation-invariant uniform LBP codes (0..P uniform, P + 1 the rest), border of ``r`` cropped."""
    from skimage.feature import local_binary_pattern

    return local_binary_pattern(img8, p, r, method="uniform")[r:-r, r:-r]


def uniform_hist(img8: np.ndarray, p: int, r: int) -> np.ndarray:
    """The ``P + 2``-bin histogram of :func:`uniform_codes`, summing to 1."""
    u = uniform_codes(img8, p, r)
    return np.bincount(u.astype(np.int64).ravel(), minlength=p + 2)[: p + 2] / u.size


def log_var(img8: np.ndarray, p: int, r: int) -> np.ndarray:
    """``log(1 + VAR_P,R)`` (the neighbours' variance; flat: 0), border of ``r`` cropped."""
    from skimage.feature import local_binary_pattern

    v = local_binary_pattern(img8, p, r, method="var")[r:-r, r:-r]
    return np.log1p(np.nan_to_num(v, nan=0.0))


def describe(imgs8: np.ndarray, var: bool = True):
    """``(U, V)``: per radius of :data:`RADII`, the cells' uniform histograms
    ``(N, P + 2)`` and (``var``) flattened log-VAR maps ``(N, pixels)``
    (float32; binned per fold by :func:`var_hists`)."""
    U, V = [[] for _ in RADII], [[] for _ in RADII]
    for im in imgs8:
        for j, (p, r) in enumerate(RADII):
            U[j].append(uniform_hist(im, p, r))
            if var:
                V[j].append(log_var(im, p, r).ravel().astype(np.float32))
    return [np.array(u) for u in U], ([np.array(v) for v in V] if var else None)


def var_edges(v: np.ndarray, train) -> np.ndarray:
    """The inner bin edges of a log-VAR map: quantiles of the training cells' pixels (every 7th)."""
    return np.quantile(v[train][:, ::VAR_PIXEL_STEP].ravel(), np.linspace(0, 1, VAR_BINS + 1)[1:-1])


def var_hists(V, train) -> list:
    """Per radius, every cell's log-VAR histogram (sums to 1) on the edges of :func:`var_edges`."""
    out = []
    for v in V:
        idx = np.searchsorted(var_edges(v, train), v)
        out.append(np.stack([np.bincount(i, minlength=VAR_BINS) for i in idx]) / v.shape[1])
    return out


def feature_matrix(name: str, U, V, train) -> np.ndarray:
    """The features of feature set ``name`` of every cell (VAR edges from ``train``)."""
    if name == "u_multi":
        return np.hstack(U)
    if name == "u_var_multi":
        return np.hstack(U + var_hists(V, train))
    return U[[f"u{p}_{r}" for p, r in RADII].index(name)]


# --- members ------------------------------------------------------------------------------------------------------

def member_names(features) -> list[str]:
    """The LBP members of these feature sets, in the page's order."""
    out = []
    for f in features:
        out += [f"lbpsvm_{f}_C{C:g}" for C in FIXED_C]
        out += [f"lbpsvm_{f}_Cinner"] * (f in INNER_C_FEATURES)
        out.append(f"lbpknn_{f}")
    return out


def label(member: str) -> str:
    """The page's name of a member."""
    if member in ee.LABELS:
        return ee.LABELS[member]
    kind, rest = member.split("_", 1)
    if kind == "lbpknn":
        return f"k-NN({FEATURES[rest]})"
    feat, c = rest.rsplit("_", 1)
    return f"SVM({FEATURES[feat]}) " + ("inner C" if c == "Cinner" else f"C={c[1:]}")


def svm(C: float, probability: bool = True):
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC

    return make_pipeline(StandardScaler(), SVC(kernel="rbf", C=C, gamma="scale", class_weight="balanced",
                                               probability=probability, random_state=0 if probability else None))


def knn():
    from sklearn.neighbors import KNeighborsClassifier
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    return make_pipeline(StandardScaler(), KNeighborsClassifier(n_neighbors=KNN_K, weights="distance"))


def inner_C(X, y, sols, Cs=INNER_C) -> float:
    """The C of the best pooled per-class average over :data:`INNER_FOLDS`
    leave-sol-range-out folds of the training cells (first best on ties)."""
    pairs = sol_range_folds(sols, INNER_FOLDS)[0]
    best = None
    for C in Cs:
        conf = np.zeros((len(CLASSES),) * 2, np.int64)
        for tr, te in pairs:
            conf += confusion_matrix(y[te], svm(C, probability=False).fit(X[tr], y[tr]).predict(X[te]), len(CLASSES))
        a = summarize(conf, CLASSES)["average"]
        if best is None or a > best[1]:
            best = (C, a)
    return best[0]


def fit_fold(features, U, V, y, sols, tr, te) -> dict:
    """``{member: (test probabilities, C)}`` of every LBP member of
    ``features`` trained on the cells ``tr`` (indices into ``U``, ``V``,
    ``y``, ``sols``)."""
    out = {}
    for f in features:
        t0 = time.perf_counter()
        X = feature_matrix(f, U, V, tr)
        for C in FIXED_C:
            out[f"lbpsvm_{f}_C{C:g}"] = (svm(C).fit(X[tr], y[tr]).predict_proba(X[te]), C)
        if f in INNER_C_FEATURES:
            C = inner_C(X[tr], y[tr], sols[tr])
            out[f"lbpsvm_{f}_Cinner"] = (svm(C).fit(X[tr], y[tr]).predict_proba(X[te]), C)
        out[f"lbpknn_{f}"] = (knn().fit(X[tr], y[tr]).predict_proba(X[te]), float("nan"))
        print(f"  {f}: {time.perf_counter() - t0:.1f} s", flush=True)
    return out


def speed(imgs8: np.ndarray, features, repeats: int = SPEED_REPEATS) -> dict:
    """Descriptor cells/s of each feature set on ``imgs8`` (one process; the
    sets alternate inside each repetition; the median counts). The VAR bins'
    edges are fixed beforehand, as a fitted member has them."""
    _, V = describe(imgs8[:20])
    edges = [var_edges(v, np.arange(len(v))) for v in V]

    def one(f, im):
        if f in ("u_multi", "u_var_multi"):
            h = [uniform_hist(im, p, r) for p, r in RADII]
            if f == "u_var_multi":
                h += [np.bincount(np.searchsorted(e, log_var(im, p, r).ravel().astype(np.float32)),
                                  minlength=VAR_BINS) for e, (p, r) in zip(edges, RADII)]
            return np.hstack(h)
        p, r = RADII[[f"u{p}_{r}" for p, r in RADII].index(f)]
        return uniform_hist(im, p, r)

    times = {f: [] for f in features}
    for _ in range(repeats):
        for f in features:
            t0 = time.perf_counter()
            for im in imgs8:
                one(f, im)
            times[f].append(time.perf_counter() - t0)
    return {"n_cells": len(imgs8), "repeats": repeats, "threads": torch.get_num_threads(),
            "cells_per_s": {f: len(imgs8) / float(np.median(t)) for f, t in times.items()}}


def verify_hog(cells: LabelledCells, tr, te, cached: Path) -> dict:
    """Refit the cached SVM(hog) member as scripts/eval_ensemble.py fits it,
    on one fold; its predictions and probabilities against the cache."""
    from asas_torch.classify.evaluate import method_probas

    train, test = cells.subset(torch.as_tensor(tr)), cells.subset(torch.as_tensor(te))
    _, d_tr, d_te = ee._descriptors("hog", train, test)
    pred, proba = method_probas(ee._setup(("svm",)), train, d_tr, test, d_te, len(CLASSES), seed=0)["svm"]
    z = np.load(cached)
    return {"pred_equal": float((np.asarray(pred) == z["pred"]).mean()),
            "proba_maxabs": float(np.abs(np.asarray(proba, np.float32) - z["proba"]).max())}


# --- caches -------------------------------------------------------------------------------------------------------

_rel = ee.rel_path


def check_ensemble_cache(cache: Path, protocols, n_folds: dict, members=REFERENCE) -> None:
    """The cached scripts/eval_ensemble.py members this screen reads are all
    there (else FileNotFoundError naming the first missing file)."""
    ee.check_cache(cache, protocols, n_folds, members)


def compute(args, cache: Path, ens_cache: Path, protocols, features, members, quick: bool) -> dict:
    """Fit every fold whose members are not all in ``cache``; the speed and
    the SVM(hog) check. Returns the run description (``run.json``)."""
    torch.set_num_threads(args.threads)
    cells = LabelledCells.from_folder(CellFolder(args.cells, classes=CLASSES), num_threads=args.threads)
    y_all, sols_all, groups_all = np.asarray(cells.labels), np.asarray(cells.sols), np.asarray(cells.groups)
    run = {"protocols": {}, "n_folds": {}, "features": list(features), "quick": quick}
    jobs, verify = [], {}
    for proto in protocols:
        pairs, run["protocols"][proto] = ee.folds(cells, proto)
        pairs = pairs[:1] if quick else pairs
        run["n_folds"][proto] = len(pairs)
        for i, (tr, te) in enumerate(pairs):
            ens = ens_cache / proto / f"fold{i}"
            labels = np.load(ens / "labels.npy")
            if len(labels) != len(te) or (labels != y_all[te]).any():
                raise SystemExit(f"{_rel(ens / 'labels.npy')}: the cached test cells are not those of {proto} fold {i} "
                                 "of these cells; rerun scripts/eval_ensemble.py on them")
            if not (quick or args.no_verify) and i == 0:
                verify[proto] = verify_hog(cells, tr, te, ens / "svm_hog.npz")
                print(f"verify {proto}: {verify[proto]}", flush=True)
            pos = np.arange(len(te))
            if quick:
                tr, pos = tr[:: QUICK_STEP[0]], pos[:: QUICK_STEP[1]]
            d = cache / proto / f"fold{i}"
            if not all((d / f).exists() for f in ["test.npz"] + [f"{m}.npz" for m in members]):
                jobs.append((proto, i, tr, te[pos], pos, d))
    if jobs:
        need = np.unique(np.concatenate([np.concatenate([tr, te]) for _, _, tr, te, _, _ in jobs]))
        t0 = time.perf_counter()
        U, V = describe(to_uint8(cells.cells[torch.as_tensor(need)]), var="u_var_multi" in features)
        print(f"descriptors of {len(need)} cells: {time.perf_counter() - t0:.1f} s", flush=True)
        for proto, i, tr, te, pos, d in jobs:
            print(f"{proto} fold {i + 1}/{run['n_folds'][proto]}: {len(tr)} training, {len(te)} test cells", flush=True)
            a, b = np.searchsorted(need, tr), np.searchsorted(need, te)
            probas = fit_fold(features, U, V, y_all[need], sols_all[need], a, b)
            d.mkdir(parents=True, exist_ok=True)
            for m, (p, C) in probas.items():
                np.savez(d / f"{m}.npz", proba=p.astype(np.float32), pred=p.argmax(1), C=C)
            np.savez(d / "test.npz", labels=y_all[te], groups=groups_all[te].astype(str), sols=sols_all[te],
                     pos=pos, index=te)
    if verify:
        (cache / "verify.json").write_text(json.dumps(verify, indent=1))
    if not args.no_speed:
        n, reps = (50, 1) if quick else (SPEED_CELLS, SPEED_REPEATS)
        rates = speed(to_uint8(cells.cells[:n]), features, reps)
        rates["machine"] = cpu_name()
        print(rates, flush=True)
        (cache / "speed.json").write_text(json.dumps(rates, indent=1))
    (cache / "run.json").write_text(json.dumps(run, indent=1))
    return run


def load(cache: Path, ens_cache: Path, run: dict, members) -> dict:
    """Per protocol: the test cells' labels and scenes, every member's
    probabilities (reference members read from ``ens_cache`` at the same
    cells) and the SVMs' C per fold, all folds concatenated."""
    data = {}
    for proto, n in run["n_folds"].items():
        ys, groups, probas, Cs = [], [], {m: [] for m in (*REFERENCE, *members)}, {}
        for i in range(n):
            d, ens = cache / proto / f"fold{i}", ens_cache / proto / f"fold{i}"
            if not (d / "test.npz").exists():
                raise FileNotFoundError(f"{_rel(d / 'test.npz')} is missing: run scripts/screen_lbp.py without --report")
            t = np.load(d / "test.npz")
            if (np.load(ens / "labels.npy")[t["pos"]] != t["labels"]).any():
                raise SystemExit(f"{_rel(ens)} and {_rel(d)} hold different test cells; rerun scripts/screen_lbp.py")
            ys.append(t["labels"])
            groups.append(t["groups"])
            for m in REFERENCE:
                probas[m].append(np.load(ens / f"{m}.npz")["proba"][t["pos"]])
            for m in members:
                z = np.load(d / f"{m}.npz")
                probas[m].append(z["proba"])
                if m.startswith("lbpsvm"):
                    Cs.setdefault(m, []).append(float(z["C"]))
        data[proto] = {"y": np.concatenate(ys), "groups": np.concatenate(groups),
                       "probas": {m: np.concatenate(p) for m, p in probas.items()}, "C": Cs}
    return data


# --- scoring ------------------------------------------------------------------------------------------------------

def summary(y, pred, groups) -> dict:
    """Per-class accuracy, average and minimum class, the confusion, and the
    share of :data:`SCENE`'s :data:`SCENE_CLASS` cells predicted so (None if
    it has none among them)."""
    s = summarize(confusion_matrix(np.asarray(y), np.asarray(pred), len(CLASSES)), CLASSES)
    c = CLASSES.index(SCENE_CLASS)
    sel = (np.asarray(groups) == SCENE) & (np.asarray(y) == c)
    return {"average": s["average"], "minimum": s["minimum"], "per_class": s["per_class"], "confusion": s["confusion"],
            f"{SCENE}_{SCENE_CLASS}": float((np.asarray(pred)[sel] == c).mean()) if sel.any() else None,
            f"{SCENE}_{SCENE_CLASS}_n": int(sel.sum())}


def score(probas, y, groups) -> dict:
    """:func:`summary` of the argmax of the members' mean probabilities."""
    return summary(y, np.mean(probas, axis=0).argmax(1), groups)


#: Shares of cells A, B, both get wrong, and phi (eval_ensemble's).
error_overlap = ee.overlap


def _kept(s: dict) -> dict:
    return {k: s[k] for k in ("average", "minimum", "per_class", "weights") if k in s}


def weighted(probas, y, weights) -> dict:
    """Per-class summary of the argmax of ``sum_i w_i p_i`` (eval_ensemble's)."""
    return _kept(ee.weighted_score(probas, y, weights))


def oracle(probas, y, steps: int = 10) -> dict:
    """The best weights on these very cells (eval_ensemble's): an upper bound, not a method."""
    return _kept(ee.best_weights(probas, y, steps))


def rows(members) -> list[tuple]:
    return ([(m,) for m in REFERENCE] + [(m,) for m in members] + REFERENCE_ENSEMBLES
            + [base + (m,) for m in members for base in WITH_LBP])


def evaluate(data: dict, members) -> dict:
    table = {" + ".join(r): {p: score([d["probas"][m] for m in r], d["y"], d["groups"]) for p, d in data.items()}
             for r in rows(members)}
    overlap = {p: [{"members": [a, b], **error_overlap(d["probas"][a], d["probas"][b], d["y"])}
                   for a in (*OVERLAP_REFERENCE, *members) for b in OVERLAP_WITH if a != b]
               for p, d in data.items()}
    lbp = [m for m in ORACLE_LBP if m in members] or [m for m in members if m.endswith("_C10")]
    oracles = []
    for extra in [()] + [(m,) for m in lbp]:
        ms = ORACLE_BASE + extra
        o = {"members": list(ms)}
        for p, d in data.items():
            o[p] = oracle([d["probas"][m] for m in ms], d["y"])
        if "sol-range" in data and "sol" in data:
            o["sol at the sol-range weights"] = weighted([data["sol"]["probas"][m] for m in ms], data["sol"]["y"],
                                                        o["sol-range"]["weights"])
        oracles.append(o)
    inner = {f"{p}/{m}": Cs for p, d in data.items() for m, Cs in d["C"].items() if m.endswith("_Cinner")}
    return {"table": table, "overlap": overlap, "oracle": oracles, "inner_C": inner}


# --- page ---------------------------------------------------------------------------------------------------------

_pct = ee._pct


def _row_label(key: str) -> str:
    return " + ".join(label(m) for m in key.split(" + "))


def conclusion(table: dict, oracles: list) -> str:
    """Whether the target is reached; the best row with an LBP member against
    the best without one (sol-range average), and the oracle's bound."""
    sr = {k: v["sol-range"] for k, v in table.items() if "sol-range" in v}
    if not sr:
        return "No sol-range result."
    hit = [k for k, s in sr.items() if s["average"] >= TARGET_AVERAGE and s["minimum"] >= TARGET_MINIMUM]
    with_lbp = max((k for k in sr if "lbp" in k), key=lambda k: sr[k]["average"])
    without = max((k for k in sr if "lbp" not in k), key=lambda k: sr[k]["average"])

    def both(k):
        s = f"{_pct(sr[k]['average'])} % (minimum {_pct(sr[k]['minimum'])} %)"
        if "sol" in table[k]:
            s += f", sol split {_pct(table[k]['sol']['average'])} % (minimum {_pct(table[k]['sol']['minimum'])} %)"
        return s

    text = [f"**The target (sol-range average >= {100 * TARGET_AVERAGE:.0f} %, every class >= "
            f"{100 * TARGET_MINIMUM:.0f} %) is {'reached' if hit else 'not reached'}**"
            + (f" (by {', '.join(_row_label(k) for k in hit)})" if hit else "") + ".",
            f"The best row with an LBP member, {_row_label(with_lbp)}, scores {both(with_lbp)}; the best row here without one, "
            f"{_row_label(without)}, {both(without)}."]
    bounds = [o for o in oracles if len(o["members"]) > len(ORACLE_BASE) and "sol-range" in o]
    if bounds:
        o = max(bounds, key=lambda o: o["sol-range"]["average"])
        text.append(f"Even weights chosen on the sol-range test cells themselves (the oracle, over "
                    f"{' + '.join(label(m) for m in ORACLE_BASE)} + one of {len(bounds)} LBP members) give at most "
                    f"{_pct(o['sol-range']['average'])} % (minimum {_pct(o['sol-range']['minimum'])} %), by "
                    f"{' + '.join(label(m) for m in o['members'])} (an upper bound, not a result).")
    return " ".join(text)


def write_report(res: dict, run: dict, rates: dict, verify: dict, ens_rates: dict, md_path: Path, command: str) -> None:
    protos = list(run["protocols"])
    sc = f"{SCENE} {SCENE_CLASS}"
    lines = [
        "# Rotation-invariant uniform LBP as an ensemble member (issue 12 screen)", "",
        f"Command: `{command}` (probabilities cached per fold under `runs/lbp/`, `--report` rewrites this page from "
        "them; it reads the cached members of `python scripts/eval_ensemble.py` under `runs/ensemble/`). "
        "Method (the script's docstring has it in full): histograms of scikit-image's rotation-invariant uniform "
        "LBP codes (`method=\"uniform\"`, P + 2 bins) of each cell as 8-bit grey at (P, R) = "
        + ", ".join(f"({p}, {r})" for p, r in RADII) + "; `LBP multi` concatenates the three, `LBP+VAR multi` adds to it "
        f"{VAR_BINS}-bin histograms of log(1 + VAR_P,R) on bin edges from the fold's training cells. Members "
        f"fitted on each fold's training cells only: RBF SVM (standardised features, class-balanced, Platt "
        f"probabilities) with C = {', '.join(f'{c:g}' for c in FIXED_C)} or `inner C` (chosen from "
        f"{', '.join(f'{c:g}' for c in INNER_C)} on {INNER_FOLDS} leave-sol-range-out folds of the training "
        f"cells), and k-NN (k = {KNN_K}, distance-weighted). CNN x3 seeds (TTA), SVM(hog) and k-NN+IT(hog) are "
        "the cached members of [ensemble_sol_split.md](ensemble_sol_split.md), not retrained. `A + B` rows "
        "average the members' probabilities with equal weights; every row predicts the argmax.", "",
        *[f"- `{p}`: {run['protocols'][p]}." for p in protos], "",
        f"Columns: pooled per-class accuracy (%) over the test cells of all folds (confusions summed); **average** "
        f"is the per-class average, minimum the worst class; `{sc}`: the share of scene {SCENE}'s {SCENE_CLASS} "
        f"cells predicted {SCENE_CLASS} (the site where the ensembles fail, docs/classification.md; "
        + ", ".join(f"{next(iter(res['table'].values()))[p][f'{SCENE}_{SCENE_CLASS}_n']} cells in {p}" for p in protos)
        + ").", ""]
    if verify:
        lines += ["Check: SVM(hog) refitted on the first fold of each protocol as eval_ensemble.py fits it equals its "
                  "cache (" + "; ".join(f"{p}: {100 * v['pred_equal']:.1f} % of predictions equal, largest "
                                       f"probability difference {v['proba_maxabs']:.1g}" for p, v in verify.items()) + ").", ""]
    head = "| method | " + " | ".join(f"{p} **average** | {p} minimum | {p} sand / bedrock / gravel | {p} {sc}"
                                       for p in protos) + " |"
    lines += [head, "|---|" + "---|" * (4 * len(protos))]
    for key, r in res["table"].items():
        cols = []
        for p in protos:
            s = r[p]
            cols += [f"**{_pct(s['average'])}**", _pct(s["minimum"]), " / ".join(_pct(s["per_class"][c]) for c in CLASSES),
                     _pct(s[f"{SCENE}_{SCENE_CLASS}"])]
        lines.append(f"| {_row_label(key)} | " + " | ".join(cols) + " |")
    if res["inner_C"]:
        lines += ["", "Inner C per fold: " + "; ".join(f"{k.split('/')[0]} {label(k.split('/')[1])}: "
                                                       + ", ".join(f"{c:g}" for c in v)
                                                       for k, v in res["inner_C"].items()) + "."]
    lines += ["", "Error overlap (argmax of each member's probabilities, all test cells): phi, the correlation of the "
                  "two members' error indicators (0 = independent errors, 1 = wrong on the same cells), and the "
                  "share of cells the member gets wrong:", "",
              "| member | " + " | ".join(f"{p} wrong | {p} phi vs " + f" | {p} phi vs ".join(label(b) for b in OVERLAP_WITH)
                                        for p in protos) + " |",
              "|---|" + "---|" * (len(protos) * (1 + len(OVERLAP_WITH)))]
    for a in dict.fromkeys(o["members"][0] for o in res["overlap"][protos[0]]):
        cols = []
        for p in protos:
            od = {o["members"][1]: o for o in res["overlap"][p] if o["members"][0] == a}
            cols.append(_pct(next(iter(od.values()))["a_wrong"]))
            cols += ["-" if b not in od or od[b]["phi"] is None else f"{od[b]['phi']:.2f}" for b in OVERLAP_WITH]
        lines.append(f"| {label(a)} | " + " | ".join(cols) + " |")
    lines += ["", "**Oracle, an upper bound, not a result**: the weighted mean of the members whose weights "
                  "(multiples of 0.1) score the best average on the *test* cells themselves, per protocol; "
                  "`sol at the sol-range weights` applies the sol-range oracle's weights to the sol split. No "
                  "tuned weighting of these members can beat it on these cells:", "",
              "| members | " + " | ".join(f"{p} oracle weights | {p} oracle average | {p} oracle minimum" for p in protos)
              + (" | sol at the sol-range weights: average | minimum |" if len(protos) == 2 else " |"),
              "|---|" + "---|" * (3 * len(protos) + 2 * (len(protos) == 2))]
    for o in res["oracle"]:
        cols = []
        for p in protos:
            cols += [" / ".join(f"{w:g}" for w in o[p]["weights"]), _pct(o[p]["average"]), _pct(o[p]["minimum"])]
        if "sol at the sol-range weights" in o:
            s = o["sol at the sol-range weights"]
            cols += [_pct(s["average"]), _pct(s["minimum"])]
        lines.append(f"| {' + '.join(label(m) for m in o['members'])} | " + " | ".join(cols) + " |")
    if rates:
        lines += ["", f"Descriptor speed (cells/s, 50 x 50 cells, the LBP histograms alone, no classifier): "
                      f"{rates['n_cells']} cells, median of {rates['repeats']} alternating passes, one process, "
                      f"{rates['threads']} thread, on {rates['machine']}, 2 shared cores (ratios matter more than "
                      "absolute numbers): " + ", ".join(f"{FEATURES[f]} {v:,.0f}" for f, v in rates["cells_per_s"].items())
                  + "." + (" For scale, the parts in `runs/ensemble/speed.json` (eval_ensemble.py's own "
                           "measurement, 512 cells): " + ", ".join(
                               f"{k} {ens_rates['cells_per_s'][k]:,.0f}" for k in ("descriptor hog", "CNN", "CNN TTA")
                               if k in ens_rates.get("cells_per_s", {})) + "." if ens_rates else "")]
    lines += ["", "## Conclusion", "", conclusion(res["table"], res["oracle"])]
    md_path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cells", default=str(ROOT.parent / "shared/data/mars/cells"))
    ap.add_argument("--protocols", default="sol-range,sol", help="comma-separated: sol-range, sol")
    ap.add_argument("--ensemble-cache", default=str(ROOT / "runs/ensemble"),
                    help="the cache of scripts/eval_ensemble.py (read only)")
    ap.add_argument("--cache", default=str(ROOT / "runs/lbp"))
    ap.add_argument("--out", default=str(ROOT / "docs/results"), help="folder of the page and its JSON")
    ap.add_argument("--threads", type=int, default=1, help="BLAS/OpenMP and torch threads (default 1)")
    ap.add_argument("--quick", action="store_true",
                    help=f"{', '.join(QUICK_FEATURES)} only, the first fold, a sixth of the cells; all under CACHE/quick")
    ap.add_argument("--report", action="store_true", help="only the page from the cache")
    ap.add_argument("--no-speed", action="store_true", help="keep CACHE/speed.json as it is")
    ap.add_argument("--no-verify", action="store_true", help="skip refitting SVM(hog) against its cache")
    args = ap.parse_args(argv)
    protocols = [p for p in args.protocols.split(",") if p]
    if not protocols or any(p not in PROTOCOLS for p in protocols):
        ap.error(f"--protocols: expected some of {', '.join(PROTOCOLS)}, got {args.protocols!r}")
    cache, out, ens_cache = Path(args.cache), Path(args.out), Path(args.ensemble_cache)
    if args.quick:
        cache = out = cache / "quick"
    features = QUICK_FEATURES if args.quick else tuple(FEATURES)
    members = member_names(features)
    try:
        check_ensemble_cache(ens_cache, protocols, {p: 1 if args.quick else N_FOLDS[p] for p in protocols})
        if args.report and not (cache / "run.json").exists():
            raise FileNotFoundError(f"{_rel(cache / 'run.json')} is missing: run scripts/screen_lbp.py without --report")
    except FileNotFoundError as e:
        ap.error(str(e))
    cache.mkdir(parents=True, exist_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    if args.report:
        run = json.loads((cache / "run.json").read_text())
    else:
        from threadpoolctl import threadpool_limits

        with threadpool_limits(args.threads), warnings.catch_warnings():
            # scikit-learn 1.9 deprecates SVC(probability=True); the screen keeps its Platt probabilities
            warnings.filterwarnings("ignore", message="The `probability` parameter", category=FutureWarning)
            run = compute(args, cache, ens_cache, protocols, features, members, args.quick)
    run["protocols"] = {p: d for p, d in run["protocols"].items() if p in protocols}
    run["n_folds"] = {p: n for p, n in run["n_folds"].items() if p in protocols}
    try:
        data = load(cache, ens_cache, run, members)
    except FileNotFoundError as e:
        ap.error(str(e))
    res = evaluate(data, members)
    read = lambda p: json.loads(p.read_text()) if p.exists() else {}  # noqa: E731
    rates, verify = read(cache / "speed.json"), read(cache / "verify.json")
    ens_rates = read(ens_cache / "speed.json")
    command = "python scripts/screen_lbp.py" + (" --quick" if args.quick else "")
    write_report(res, run, rates, verify, ens_rates, out / "lbp_screen.md", command)
    (out / "lbp_screen.json").write_text(json.dumps(
        {"command": command, "protocols": run["protocols"], "features": {f: FEATURES[f] for f in features},
         "members": {m: label(m) for m in (*REFERENCE, *members)}, "speed": rates, "verify": verify, **res}, indent=1))
    print((out / "lbp_screen.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
