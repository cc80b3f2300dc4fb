"""Variants of the CNN baseline on the sol split and the sol-range CV (issue 12).

Each variant is a set of :class:`~asas_torch.classify.cnn.CNNClassifier`
parameters (:data:`VARIANTS`), trained exactly as ``scripts/train_cnn.py``
trains the shipped model (20 epochs at most, validation on whole held-out
training sols, seed 0) and scored with and without test-time averaging over
the 8 symmetries of the square (the same weights: ``tta`` only changes
``predict_proba``):

- ``sol``: train on sols < 401, test on the later sols (the split of
  ``asas eval --split sol`` and ``scripts/train_cnn.py``);
- ``sol-range``: the 5 leave-sol-range-out folds of ``asas eval --folds 5
  --group-by sol-range`` (``sol_range_folds``), confusions summed over folds.

    python scripts/cnn_variants.py --variants baseline,cell --protocols sol
    python scripts/cnn_variants.py --report          # the table of every stored result
    python scripts/cnn_variants.py --speed           # inference cells/s, alternating configurations

One JSON per variant and protocol goes to ``--out`` (default
``runs/cnn_variants``), so variants can run in separate processes;
``--report`` writes ``--out/cnn_variants.md`` from them.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from asas_torch.classify.cnn import CNNClassifier  # noqa: E402
from asas_torch.classify.metrics import confusion_matrix, summarize  # noqa: E402
from asas_torch.classify.selection import sol_range_folds  # noqa: E402
from asas_torch.data.cells import LabelledCells  # noqa: E402
from asas_torch.data.dataset import CellFolder  # noqa: E402

CLASSES = ["sand", "bedrock", "gravel"]
_AUG = ("flip", "rot90", "photometric")
#: Named variants: CNNClassifier parameters over its defaults (each names its
#: input_norm, so the table does not move with the defaults; "baseline" is
#: the CNN before issue 12's variants).
VARIANTS = {
    "baseline": {"input_norm": "dataset"},
    "cell": {"input_norm": "cell"},
    "cell+mean": {"input_norm": "cell+mean"},
    "strong_photometric": {"input_norm": "dataset", "augment": ("flip", "rot90", "photometric_strong")},
    "cell+strong": {"input_norm": "cell", "augment": ("flip", "rot90", "photometric_strong")},
    "cell+ls0.1": {"input_norm": "cell", "label_smoothing": 0.1},
    "cell+w24": {"input_norm": "cell", "width": 24},
    "cell+drop0.5": {"input_norm": "cell", "dropout": 0.5},
    "cell+40ep": {"input_norm": "cell", "epochs": 40},
    "cell+noval": {"input_norm": "cell", "val_fraction": 0.0},
    "noval": {"input_norm": "dataset", "val_fraction": 0.0},
    "cell+mean+noval": {"input_norm": "cell+mean", "val_fraction": 0.0},
    "energy+cell": {"arch": "energy", "input_norm": "cell"},
    "energy+cell+mean": {"arch": "energy", "input_norm": "cell+mean"},
    "cell+scale": {"input_norm": "cell", "augment": ("flip", "rot90", "photometric", "scale")},
    "cell+mixup0.2": {"input_norm": "cell", "mixup": 0.2},
    "cell+ema": {"input_norm": "cell", "ema": 0.98},
    "cell+wd0.05": {"input_norm": "cell", "weight_decay": 0.05},
    "cell+all": {"input_norm": "cell", "augment": ("flip", "rot90", "photometric", "noise", "blur", "scale")},
}
PROTOCOLS = ("sol", "sol-range")


def _scored(y, pred) -> dict:
    conf = confusion_matrix(np.asarray(y), np.asarray(pred), len(CLASSES))
    return summarize(conf, CLASSES)


def _rate(clf, cells, repeats: int = 3) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        clf.predict(cells)
        best = min(best, time.perf_counter() - t0)
    return len(cells) / best


def _fit(train: LabelledCells, params: dict, seed: int) -> tuple[CNNClassifier, float]:
    kw = {"epochs": 20, "augment": _AUG, "seed": seed, **params}
    t0 = time.perf_counter()
    clf = CNNClassifier(**kw).fit_folder(train, group_by="sol")
    return clf, time.perf_counter() - t0


def _folds(cells: LabelledCells, protocol: str, cut: int):
    sols = np.asarray(cells.sols)
    if protocol == "sol":
        return [(np.flatnonzero(sols < cut), np.flatnonzero(sols >= cut))]
    return sol_range_folds(sols, 5)[0]


def run_variant(cells: LabelledCells, name: str, protocol: str, cut: int, seed: int) -> dict:
    """Train ``name`` on every fold of ``protocol``: summed confusions with
    and without TTA, fit seconds, cells/s, parameters and FLOPs."""
    preds = {False: [], True: []}
    truth, fits, rates, epochs = [], [], {False: [], True: []}, []
    clf = None
    for tr, te in _folds(cells, protocol, cut):
        train, test = cells.subset(torch.as_tensor(tr)), cells.subset(torch.as_tensor(te))
        clf, fit_s = _fit(train, VARIANTS[name], seed)
        fits.append(fit_s)
        epochs.append((clf.best_epoch_, clf.epochs_run_, clf.val_score_))
        truth.append(np.asarray(test.labels))
        for tta in (False, True):
            clf.tta = tta
            preds[tta].append(np.asarray(clf.predict(test.cells)))
            rates[tta].append(_rate(clf, test.cells[:512]))
        print(f"{name} {protocol} fold {len(fits)}: fit {fit_s:.0f} s, best epoch {clf.best_epoch_} of "
              f"{clf.epochs_run_}", flush=True)
    y = np.concatenate(truth)
    clf.tta = False  # flops_per_cell counts one forward pass; the report multiplies for TTA
    out = {"variant": name, "protocol": protocol, "params": {k: list(v) if isinstance(v, tuple) else v
                                                             for k, v in VARIANTS[name].items()},
           "n_parameters": clf.n_parameters(), "flops_per_cell": clf.flops_per_cell(int(cells.cells.shape[-1])),
           "fit_s": fits, "epochs": epochs}
    for tta in (False, True):
        key = "tta" if tta else "plain"
        out[key] = _scored(y, np.concatenate(preds[tta]))
        out[key]["cells_per_s"] = float(np.median(rates[tta]))
    return out


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def report(out_dir: Path) -> str:
    """The markdown table of every stored result in ``out_dir``."""
    rows = []
    order = {n: i for i, n in enumerate(VARIANTS)}
    results = [json.loads(p.read_text()) for p in sorted(out_dir.glob("*.json"))]
    results.sort(key=lambda r: (PROTOCOLS.index(r["protocol"]), order.get(r["variant"], 99), r.get("seed", 0)))
    head = ("| protocol | variant | TTA | sand | bedrock | gravel | **average** | minimum | "
            "parameters | MFLOP/cell | fit s |")
    rows += [head, "|" + "---|" * (head.count("|") - 1)]
    for r in results:
        for key in ("plain", "tta"):
            m = r[key]
            flops = r["flops_per_cell"] * (8 if key == "tta" else 1) / 1e6
            seed = f" (seed {r['seed']})" if r.get("seed", 0) else ""
            rows.append(f"| {r['protocol']} | {r['variant']}{seed} | {'8' if key == 'tta' else '-'} | "
                        + " | ".join(_pct(m["per_class"][c]) for c in CLASSES)
                        + f" | **{_pct(m['average'])}** | {_pct(m['minimum'])} | "
                          f"{r['n_parameters']:,} | {flops:.1f} | {sum(r['fit_s']):.0f} |")
    return "\n".join(rows) + "\n"


def speed(n_cells: int = 512, repeats: int = 5) -> str:
    """Inference cells/s of each network and input norm, with and without
    TTA, on random 50x50 cells (the rate does not depend on the weights):
    the configurations alternate inside every repetition and the median
    counts, so a load that changes over the run hits them alike."""
    from asas_torch.classify.cnn_network import ARCHITECTURES

    configs = [("resnet", "dataset", False), ("resnet", "dataset", True), ("resnet", "cell", False),
               ("resnet", "cell", True), ("energy", "cell", False)]
    cells = torch.rand(n_cells, 1, 50, 50, generator=torch.Generator().manual_seed(0))
    clfs = []
    for arch, norm, tta in configs:
        clf = CNNClassifier(arch=arch, input_norm=norm, tta=tta)
        clf.model_ = ARCHITECTURES[arch](len(CLASSES), input_norm=norm).eval()
        clf._set_classes(len(CLASSES), CLASSES)
        clfs.append(clf)
    times = [[] for _ in clfs]
    for _ in range(repeats):
        for clf, t in zip(clfs, times):
            t0 = time.perf_counter()
            clf.predict(cells)
            t.append(time.perf_counter() - t0)
    rates = [n_cells / float(np.median(t)) for t in times]
    rows = ["| network | input norm | TTA | cells/s (median of %d) | relative to the first row | MFLOP/cell |"
            % repeats, "|---|---|---|---|---|---|"]
    for (arch, norm, tta), clf, r in zip(configs, clfs, rates):
        rows.append(f"| {arch} | {norm} | {'8' if tta else '-'} | {r:,.0f} | {r / rates[0]:.2f} | "
                    f"{clf.flops_per_cell(50) / 1e6:.1f} |")
    return "\n".join(rows) + f"\n\n{torch.get_num_threads()} torch thread(s), batches of {n_cells} cells.\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cells", default=str(ROOT.parent / "shared/data/mars/cells"))
    p.add_argument("--variants", default="baseline", help=f"comma-separated names of {', '.join(VARIANTS)}")
    p.add_argument("--protocols", default="sol", help="comma-separated: sol, sol-range")
    p.add_argument("--cut", type=int, default=401, help="first test sol of the sol split (default 401)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--out", default=str(ROOT / "runs/cnn_variants"))
    p.add_argument("--report", action="store_true", help="only write the table of the stored results")
    p.add_argument("--speed", action="store_true", help="only measure inference cells/s (writes speed.md)")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.speed:
        torch.set_num_threads(args.threads)
        text = speed()
        (out / "speed.md").write_text(text)
        print(text)
        return 0
    if args.report:
        text = report(out)
        (out / "cnn_variants.md").write_text(text)
        print(text)
        return 0
    names = [v for v in args.variants.split(",") if v]
    protocols = [v for v in args.protocols.split(",") if v]
    bad = [v for v in names if v not in VARIANTS] + [v for v in protocols if v not in PROTOCOLS]
    if bad:
        p.error(f"unknown variant or protocol: {', '.join(bad)}")
    torch.set_num_threads(args.threads)
    cells = LabelledCells.from_folder(CellFolder(args.cells, classes=CLASSES))
    for protocol in protocols:
        for name in names:
            r = run_variant(cells, name, protocol, args.cut, args.seed)
            r["seed"] = args.seed
            tag = "" if args.seed == 0 else f"__seed{args.seed}"
            (out / f"{protocol}__{name}{tag}.json").write_text(json.dumps(r, indent=2))
            print(f"{name} {protocol}: average {_pct(r['plain']['average'])}, TTA {_pct(r['tta']['average'])}",
                  flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
