"""Test-time batch-norm adaptation of the CNN baseline on the sol splits (issue 12).

The CNN's batch-norm layers normalise with the statistics of the training
cells. Re-estimating them on the cells to classify (AdaBN: Y. Li, N. Wang,
J. Shi, X. Hou, J. Liu, "Adaptive batch normalization for practical domain
adaptation", Pattern Recognition 80 (2018) 109-117) is the cheapest domain
adaptation there is: no labels, no retraining, one forward pass over the
target cells. Each network here trains exactly as ``scripts/cnn_variants.py``
trains its default variant (``cell``: at most 20 epochs, validation on
whole held-out training sols); the same weights are then scored

- ``none``: as trained;
- ``all``: every batch norm's mean and variance replaced by those of the
  whole test side (the unlabelled cells of the later sols, or of the fold);
- ``all, alpha 0.5``: the mean of the training and the test statistics
  (the prior-weighted form of S. Schneider et al., "Improving robustness
  against common corruptions by covariate shift adaptation", NeurIPS 2020),
  each layer's taken through the blended layers before it;
- ``stem``: only the first layer's batch norm adapted (the layer nearest
  to exposure, blur and noise, farthest from the classes);
- ``all, class-weighted``: every batch norm adapted on the test cells
  weighted so that their class mix is the training cells' (weight of a cell:
  the training share of its predicted class over the test share of that
  class; predictions of the unadapted network, then twice of the network
  adapted so): the statistics of a batch carry its class mix, and this
  takes the mix out;
- ``per scene``: every batch norm adapted on each panorama's own cells (what
  a rover could do one image at a time; panoramas with fewer than 16 test
  cells keep the training statistics);

each with and without test-time averaging over the 8 symmetries.

    python scripts/cnn_bn_adapt.py                    # both protocols, writes docs/results/cnn_bn_adapt.md
    python scripts/cnn_bn_adapt.py --protocols sol --seed 1

One JSON per protocol and seed goes to ``--out`` (default ``runs/cnn_bn_adapt``);
the page is written from every stored JSON.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

import cnn_variants  # noqa: E402
from asas_torch.data.cells import LabelledCells  # noqa: E402
from asas_torch.data.dataset import CellFolder  # noqa: E402

CLASSES = cnn_variants.CLASSES
#: Adaptations: (name, which batch norms, weight of the training statistics).
ADAPTATIONS = [("none", None, 1.0), ("all", "all", 0.0), ("all, alpha 0.5", "all", 0.5), ("stem", "stem", 0.0)]
MIN_SCENE_CELLS = 16


def adapted(model: nn.Module, cells: torch.Tensor, which: str = "all", alpha: float = 0.0,
            weights: torch.Tensor | None = None) -> nn.Module:
    """A copy of ``model`` whose batch norms (``which``: ``all`` or ``stem``)
    hold ``alpha`` x their training statistics + ``1 - alpha`` x the mean
    and (unbiased, as batch norm keeps it) variance of their inputs over
    ``cells``, each cell weighted by ``weights`` (None: equally); each
    layer's input goes through the layers before it already adapted."""
    m = copy.deepcopy(model).eval()
    norms = [b for b in m.modules() if isinstance(b, nn.BatchNorm2d)]
    if which == "stem":
        norms = norms[:1]
    w = torch.ones(len(cells)) if weights is None else weights
    w = (w / w.sum()).view(-1, 1, 1, 1)

    def forward(bn, x):
        n = x.shape[0] * x.shape[2] * x.shape[3]
        mu = (w * x.mean(dim=(2, 3), keepdim=True)).sum(0).flatten()
        var = (w * (x - mu.view(1, -1, 1, 1)).square().mean(dim=(2, 3), keepdim=True)).sum(0).flatten() * n / (n - 1)
        bn.running_mean.mul_(alpha).add_((1 - alpha) * mu)
        bn.running_var.mul_(alpha).add_((1 - alpha) * var)
        return F.batch_norm(x, bn.running_mean, bn.running_var, bn.weight, bn.bias, False, 0.0, bn.eps)

    for b in norms:
        b.forward = forward.__get__(b)
    with torch.no_grad():
        m(cells)
    for b in norms:
        del b.forward
    return m


def class_weights(pred: np.ndarray, train_share: np.ndarray) -> torch.Tensor:
    """Per test cell: the training share of its predicted class over the
    test share of that class (classes never predicted weigh nothing)."""
    test_share = np.bincount(pred, minlength=len(train_share)) / len(pred)
    ratio = np.divide(train_share, test_share, out=np.zeros_like(train_share), where=test_share > 0)
    return torch.as_tensor(ratio[pred], dtype=torch.float32)


def class_weighted(model: nn.Module, cells: torch.Tensor, train_share: np.ndarray, rounds: int = 3) -> nn.Module:
    """:func:`adapted` with the weights of :func:`class_weights`, from the
    unadapted network's predictions, then ``rounds - 1`` times from the last
    adapted network's."""
    current = model
    for _ in range(rounds):
        with torch.no_grad():
            pred = current(cells).argmax(1).numpy()
        current = adapted(model, cells, weights=class_weights(pred, train_share))
    return current


def scored_proba(clf, model: nn.Module, cells: torch.Tensor, tta: bool) -> np.ndarray:
    """``clf.predict_proba`` (with or without TTA) through ``model``."""
    view = copy.copy(clf)
    view.model_, view.tta = model, tta
    return view.predict_proba(cells).numpy()


def run(cells: LabelledCells, protocol: str, cut: int, seed: int) -> dict:
    names = [a[0] for a in ADAPTATIONS] + ["all, class-weighted", "per scene"]
    probas = {(n, tta): [] for n in names for tta in (False, True)}
    truth = []
    for i, (tr, te) in enumerate(cnn_variants._folds(cells, protocol, cut)):
        train, test = cells.subset(torch.as_tensor(tr)), cells.subset(torch.as_tensor(te))
        clf, fit_s = cnn_variants._fit(train, cnn_variants.VARIANTS["cell"], seed)
        model, x = clf.model_.eval(), test.cells
        truth.append(np.asarray(test.labels))
        share = np.bincount(np.asarray(train.labels), minlength=len(CLASSES)) / len(train.labels)
        models = {name: model if which is None else adapted(model, x, which, alpha)
                  for name, which, alpha in ADAPTATIONS}
        models["all, class-weighted"] = class_weighted(model, x, share)
        scenes = np.asarray(test.groups)
        per_scene = [(at, adapted(model, x[at]) if len(at) >= MIN_SCENE_CELLS else model)
                     for at in (np.flatnonzero(scenes == s) for s in np.unique(scenes))]
        for tta in (False, True):
            for name, mdl in models.items():
                probas[(name, tta)].append(scored_proba(clf, mdl, x, tta))
            p = np.zeros((len(x), len(CLASSES)), dtype=np.float32)
            for at, mdl in per_scene:
                p[at] = scored_proba(clf, mdl, x[at], tta)
            probas[("per scene", tta)].append(p)
        print(f"{protocol} fold {i}: fit {fit_s:.0f} s, best epoch {clf.best_epoch_} of {clf.epochs_run_}", flush=True)
    y = np.concatenate(truth)
    rows = []
    for (name, tta), ps in probas.items():
        m = cnn_variants._scored(y, np.concatenate(ps).argmax(1))
        rows.append({"adaptation": name, "tta": tta, "average": m["average"], "minimum": m["minimum"],
                     "per_class": m["per_class"]})
    return {"protocol": protocol, "seed": seed, "n_test": int(len(y)), "rows": rows}


def report(out_dir: Path) -> str:
    results = sorted((json.loads(p.read_text()) for p in out_dir.glob("*.json")),
                     key=lambda r: (cnn_variants.PROTOCOLS.index(r["protocol"]), r["seed"]))
    lines = ["| protocol | seed | batch-norm statistics | TTA | sand | bedrock | gravel | **average** | minimum |",
             "|---|---|---|---|---|---|---|---|---|"]
    pct = cnn_variants._pct
    for r in results:
        for row in r["rows"]:
            lines.append(f"| {r['protocol']} | {r['seed']} | {row['adaptation']} | {'8' if row['tta'] else '-'} | "
                         + " | ".join(pct(row["per_class"][c]) for c in CLASSES)
                         + f" | **{pct(row['average'])}** | {pct(row['minimum'])} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cells", default=str(ROOT.parent / "shared/data/mars/cells"))
    p.add_argument("--protocols", default="sol,sol-range", help="comma-separated: sol, sol-range")
    p.add_argument("--cut", type=int, default=401, help="first test sol of the sol split (default 401)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--out", default=str(ROOT / "runs/cnn_bn_adapt"))
    p.add_argument("--page", default=str(ROOT / "docs/results/cnn_bn_adapt.md"))
    p.add_argument("--report", action="store_true", help="only write the page from the stored results")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if not args.report:
        protocols = [v for v in args.protocols.split(",") if v]
        bad = [v for v in protocols if v not in cnn_variants.PROTOCOLS]
        if bad:
            p.error(f"unknown protocol: {', '.join(bad)}")
        torch.set_num_threads(args.threads)
        cells = LabelledCells.from_folder(CellFolder(args.cells, classes=CLASSES))
        for protocol in protocols:
            r = run(cells, protocol, args.cut, args.seed)
            (out / f"{protocol}__seed{args.seed}.json").write_text(json.dumps(r, indent=2))
    table = report(out)
    page = Path(args.page)
    page.write_text(PAGE_HEAD + table)
    print(table)
    return 0


PAGE_HEAD = """# Test-time batch-norm adaptation of the CNN (issue 12)

Command: `python scripts/cnn_bn_adapt.py` (and `--protocols sol --seed 1`);
method, protocols and the adaptations: the script's docstring. The CNN is
the default `cell` variant trained as in
[cnn_variants.md](cnn_variants.md); only the batch-norm statistics used at
test time differ between rows of one protocol and seed. `sol`: train sols <
401, test sols 401-429 (975 cells); `sol-range`: the 5 leave-sol-range-out
folds, confusions summed. Per-class accuracy, %; **average** is the
per-class average. What the rows say: docs/classification.md, "Test-time
batch-norm adaptation (AdaBN) lost".

"""

if __name__ == "__main__":
    raise SystemExit(main())
