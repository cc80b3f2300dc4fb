"""Train the CNN baseline on earlier sols, test on later ones, beside HOG
k-NN and SVM on the same split, and write ``checkpoints/cnn.ckpt``.

The split: every cell of a sol below ``--cut`` trains, the rest tests
(default 401: 33 % of the sand / bedrock / gravel cells of
``../shared/data/mars/cells`` test, every class on both sides). Inside the
training sols the CNN holds out whole sols for validation (early stopping,
learning-rate schedule). The classical methods use the default config (HOG,
k = 15, linear SVM C = 3) and the existing classifiers, so the comparison is
one run.

    python scripts/train_cnn.py                         # chosen augmentation, writes checkpoints/cnn.ckpt
    python scripts/train_cnn.py --ablation              # every augmentation variant, no checkpoint
    python scripts/train_cnn.py --augment none --no-save

Results go to ``--out`` (default ``runs/train_cnn``): ``results.json``,
``results.md`` and one TensorBoard folder per CNN variant.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from asas_torch.classify.cnn import DEFAULT_AUGMENT, CNNClassifier  # noqa: E402
from asas_torch.classify.knn import KNNClassifier  # noqa: E402
from asas_torch.classify.metrics import confusion_matrix, summarize  # noqa: E402
from asas_torch.classify.svm import SVMClassifier  # noqa: E402
from asas_torch.config import Config  # noqa: E402
from asas_torch.data.cells import LabelledCells  # noqa: E402
from asas_torch.data.dataset import CellFolder  # noqa: E402
from asas_torch.descriptors.registry import build_descriptor, describe  # noqa: E402

CLASSES = ["sand", "bedrock", "gravel"]
#: Augmentation variants of the ablation ("all" adds noise, blur and scale).
VARIANTS = {
    "flip+rot90+photometric": ("flip", "rot90", "photometric"),
    "flip+rot90": ("flip", "rot90"),
    "all": ("flip", "rot90", "photometric", "noise", "blur", "scale"),
    "none": (),
}


def sol_split(cells, cut: int):
    if cells.sols is None or any(s is None for s in cells.sols):
        raise SystemExit("--cells: every cell needs a sol (the manifest's sol column or a Mars-style file name)")
    sols = np.array(cells.sols)
    train, test = cells.subset(torch.as_tensor(sols < cut)), cells.subset(torch.as_tensor(sols >= cut))
    for name, part in (("train", train), ("test", test)):
        missing = [c for c, n in part.counts().items() if n == 0]
        if missing:
            raise SystemExit(f"--cut {cut}: no {', '.join(missing)} cells in the {name} sols; choose another cut")
    return train, test, sols


def rate(fn, cells, repeats: int = 3) -> float:
    """Best-of cells/s of ``fn(cells)``."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(cells)
        best = min(best, time.perf_counter() - t0)
    return len(cells) / best


def scored(y_true, y_pred, seconds=None) -> dict:
    conf = confusion_matrix(np.asarray(y_true), np.asarray(torch.as_tensor(y_pred)), len(CLASSES))
    return summarize(conf, CLASSES, seconds)


def classical(train, test, cfg) -> dict:
    desc = build_descriptor(cfg.descriptor)
    d_tr = describe(desc, train.cells)
    d_te = describe(desc, test.cells)
    hog_rate = rate(lambda c: describe(desc, c), test.cells)
    out = {}
    knn = KNNClassifier(cfg.classifier.k, class_weight=cfg.classifier.knn_class_weight).fit(d_tr, train.labels, len(CLASSES))
    out["hog_knn"] = scored(test.labels, knn.predict(d_te))
    out["hog_knn"]["cells_per_s_end_to_end"] = 1 / (1 / hog_rate + 1 / rate(knn.predict, d_te))
    svm = SVMClassifier(cfg.classifier.svm_kernel, cfg.classifier.svm_C).fit(d_tr, train.labels, len(CLASSES))
    out["hog_svm"] = scored(test.labels, svm.predict(d_te))
    out["hog_svm"]["cells_per_s_end_to_end"] = 1 / (1 / hog_rate + 1 / rate(svm.predict, d_te))
    for m in out.values():
        m["descriptor_cells_per_s"] = hog_rate
    return out


def train_cnn(train, test, augment, args, log_dir: Path, preprocess: dict) -> tuple[CNNClassifier, dict]:
    t0 = time.perf_counter()
    # Validation holds out whole sols of the training cells.
    clf = CNNClassifier(epochs=args.epochs, augment=augment, seed=args.seed, log_dir=str(log_dir)).fit_folder(
        train, group_by="sol", preprocess_config=preprocess)
    fit_s = time.perf_counter() - t0
    m = scored(test.labels, clf.predict(test.cells))
    m.update(cells_per_s_end_to_end=rate(clf.predict, test.cells), fit_s=fit_s, best_epoch=clf.best_epoch_,
             epochs_run=clf.epochs_run_, val_balanced_accuracy=clf.val_score_, n_val=clf.n_val_,
             flops_per_cell=clf.flops_per_cell(int(test.cells.shape[-1])), n_parameters=clf.n_parameters(),
             augment=list(augment))
    return clf, m


def pct(x):
    return "-" if x is None else f"{100 * x:.1f}"


def table(results: dict) -> str:
    names = list(results)
    lines = ["| | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for c in CLASSES:
        lines.append(f"| {c} | " + " | ".join(pct(results[n]["per_class"][c]) for n in names) + " |")
    for key in ("average", "minimum"):
        lines.append(f"| **{key}** | " + " | ".join(pct(results[n][key]) for n in names) + " |")
    lines.append("| val (sols) | " + " | ".join(pct(results[n].get("val_balanced_accuracy")) for n in names) + " |")
    lines.append("| cells/s | " + " | ".join(f"{results[n]['cells_per_s_end_to_end']:,.0f}" for n in names) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cells", default=str(ROOT.parent / "shared/data/mars/cells"))
    p.add_argument("--cut", type=int, default=401, help="first test sol (default 401)")
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--augment", default=",".join(DEFAULT_AUGMENT),
                   help="comma-separated augmentation groups, or 'none' (default: the chosen set)")
    p.add_argument("--ablation", action="store_true", help="train every variant of VARIANTS (writes no checkpoint)")
    p.add_argument("--out", default=str(ROOT / "runs/train_cnn"))
    p.add_argument("--checkpoint", default=str(ROOT / "checkpoints/cnn.ckpt"))
    p.add_argument("--no-save", action="store_true")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's choice)")
    args = p.parse_args(argv)
    if args.epochs < 1:
        p.error(f"--epochs must be >= 1, got {args.epochs}")
    if args.threads:
        torch.set_num_threads(args.threads)

    cfg = Config()
    cells = LabelledCells.from_folder(CellFolder(args.cells, classes=CLASSES))
    train, test, sols = sol_split(cells, args.cut)
    print(f"sol split at {args.cut}: train {len(train)} cells {train.counts()} (sols {sols.min()}-{args.cut - 1}), "
          f"test {len(test)} {test.counts()} ({100 * len(test) / len(cells):.1f} %)", flush=True)
    preprocess = dataclasses.asdict(cfg.preprocess)
    if preprocess["intensity_normalization"] != "none":
        raise SystemExit("the CNN is trained on raw cells; the default config must not normalise intensity")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    results = classical(train, test, cfg)
    print(table(results), flush=True)
    variants = VARIANTS if args.ablation else {
        "cnn": () if args.augment == "none" else tuple(a for a in args.augment.split(",") if a)}
    chosen = None
    for name, augment in variants.items():
        key = name if name == "cnn" else f"cnn[{name}]"
        clf, m = train_cnn(train, test, augment, args, out / "tensorboard" / key, preprocess)
        results[key] = m
        print(f"{key}: test avg {pct(m['average'])} (val {pct(m['val_balanced_accuracy'])}), best epoch "
              f"{m['best_epoch']} of {m['epochs_run']}, {m['fit_s']:.0f} s", flush=True)
        if chosen is None or m["val_balanced_accuracy"] > results[chosen]["val_balanced_accuracy"]:
            chosen = key
        if not args.no_save and not args.ablation:
            path = clf.save(args.checkpoint, provenance(args, train, m))
            print(f"wrote {path} ({path.stat().st_size / 1024:.0f} KiB)", flush=True)
        summary = {"cut": args.cut, "n_train": len(train), "n_test": len(test), "train_counts": train.counts(),
                   "test_counts": test.counts(), "chosen_by_validation": chosen, "results": results}
        (out / "results.json").write_text(json.dumps(summary, indent=2))
        (out / "results.md").write_text(table(results))
    print(table(results))
    print(f"chosen by validation balanced accuracy: {chosen}")
    return 0


def provenance(args, train, m: dict) -> dict:
    manifest = Path(args.cells).parent / "manifest.csv"
    # Relative to the project, as the libraries record it: no machine's path in a checkpoint.
    cells = os.path.relpath(Path(args.cells).resolve(), ROOT)
    return {"cells": cells, "classes": CLASSES, "split": f"train sol < {args.cut}",
            "n_train": len(train), "augment": m["augment"], "script": "scripts/train_cnn.py",
            "manifest_sha256": hashlib.sha256(manifest.read_bytes()).hexdigest() if manifest.is_file() else None,
            "test_average_sol_split": float(m["average"]),
            "val_balanced_accuracy": float(m["val_balanced_accuracy"])}


if __name__ == "__main__":
    raise SystemExit(main())
