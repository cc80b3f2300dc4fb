"""``asas eval``: NN, k-NN, k-NN+IT (fixed, adaptive) and SVM on labelled cells."""

from __future__ import annotations

import argparse

from asas_torch.cli import CLIError, add_config_options, resolve_config
from asas_torch.cli.library import _classes


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="train/test or grouped cross-validation of the classifiers on labelled cells")
    add_config_options(p)
    p.add_argument("--train", required=True, metavar="CELLS_DIR", help="labelled cells <root>/<class>/*.png")
    p.add_argument("--test", metavar="CELLS_DIR", help="held-out cells (default: cross-validate --train)")
    p.add_argument("--folds", type=int, default=5, help="grouped folds without --test (default 5)")
    p.add_argument("--group-by", default="scene", choices=["scene", "sol-range"],
                   help="grouping for the folds: the manifest's scene column (or the file-name scene), or "
                        "sol-range: --folds contiguous sol ranges of about equal cell counts")
    p.add_argument("--split", choices=["sol"],
                   help="sol: one split of --train, earlier sols train, later sols test (instead of folds)")
    p.add_argument("--sol-cut", type=int, help="first test sol of --split sol (default: the boundary nearest "
                                               "a 30%% test share that keeps every class on both sides)")
    p.add_argument("--calibration", choices=["none", "temperature", "isotonic"],
                   help="calibrate predict_proba on grouped inner validation folds; writes ECE (15 equal-width "
                        "bins), reliability_<method>.png, coverage_accuracy.png/.csv, calibration.md "
                        "(default: the config's classifier.calibration)")
    p.add_argument("--descriptor", choices=["hog", "gist", "textons", "fused"],
                   help="descriptor (default: the config's; fused: descriptor.parts)")
    p.add_argument("--classes", help="comma-separated classes (default: the config's); other folders are ignored")
    p.add_argument("--methods", help="comma-separated subset of: nn,knn,knn_it_fixed,knn_it_adaptive,svm,"
                                     "knn_cv,svm_it_adaptive,cnn (default: the first five; cnn is the "
                                     "Lightning CNN baseline on the raw cells)")
    p.add_argument("--cnn-epochs", type=_positive_epochs, default=12,
                   help="at most this many training epochs of the cnn method, >= 1 (default 12)")
    p.add_argument("--seed", type=int, default=0, help="fold assignment seed")
    p.add_argument("--out", required=True, help="output folder (metrics.json, table.md, PNGs, tensorboard/)")
    p.set_defaults(func=run)


def _positive_epochs(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--cnn-epochs must be an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"--cnn-epochs must be an integer >= 1, got {value}")
    return value


def _load_cells(root: str, classes: list[str], option: str, allow_empty: bool = False):
    """The labelled cells of ``root`` in the order of ``classes``, read
    through the one cell-folder dataset
    (:class:`~asas_torch.data.dataset.CellFolder`). With ``allow_empty`` (the
    test cells) a class whose folder is missing or empty simply has no cells
    (its accuracy is null)."""
    from asas_torch.data.cells import LabelledCells
    from asas_torch.data.dataset import CellFolder, CellFolderError

    try:
        return LabelledCells.from_folder(CellFolder(root, classes=classes, allow_empty=allow_empty))
    except CellFolderError as exc:
        raise CLIError(f"{option} {exc}") from None


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from asas_torch.classify.evaluate import ALL_METHODS, REQUIRED_METHODS, EvalSetup, evaluate, write_outputs
    from asas_torch.classify.thresholding import THESIS_JPL_THRESHOLD
    from asas_torch.config import to_dict
    from asas_torch.descriptors.registry import build_descriptor

    from asas_torch.cli import output_folder

    cfg = resolve_config(args)
    output_folder(args.out)  # --out must be a folder: checked before any work
    dcfg = cfg.descriptor if not args.descriptor else dataclasses.replace(cfg.descriptor, name=args.descriptor)
    cfg = dataclasses.replace(cfg, descriptor=dcfg)
    classes = _classes(args.classes) or list(cfg.classifier.classes)
    methods = tuple(m.strip() for m in args.methods.split(",")) if args.methods else REQUIRED_METHODS
    bad = [m for m in methods if m not in ALL_METHODS]
    if bad:
        raise CLIError(f"--methods: {', '.join(bad)} unknown; allowed: {', '.join(ALL_METHODS)}")
    train = _load_cells(args.train, classes, "--train")
    test = _load_cells(args.test, classes, "--test", allow_empty=True) if args.test else None
    rules = [(r.source, r.target, THESIS_JPL_THRESHOLD if r.threshold is None else r.threshold)
             for r in cfg.classifier.it_rules]
    setup = EvalSetup(
        descriptor_factory=lambda: build_descriptor(dcfg),
        classes=classes, k=cfg.classifier.k, it_rules=rules,
        intensity_normalization=cfg.preprocess.intensity_normalization,
        svm_kernel=cfg.classifier.svm_kernel, svm_C=cfg.classifier.svm_C, methods=methods,
        chunk_size=dcfg.chunk_size, descriptor_name=dcfg.name, adaptive_rule=cfg.classifier.adaptive_rule,
        knn_class_weight=cfg.classifier.knn_class_weight,
        homogeneous=dcfg.name in ("hog", "gist"), cnn_epochs=args.cnn_epochs,
        calibration=args.calibration or cfg.classifier.calibration,
    )
    if (args.split or args.group_by == "sol-range") and args.test:
        raise CLIError("--split sol / --group-by sol-range split --train; they cannot be used with --test")
    try:
        metrics = evaluate(train, setup, test=test, folds=args.folds, seed=args.seed, group_by=args.group_by,
                           split=args.split, sol_cut=args.sol_cut)
    except ValueError as exc:  # a sol split the cells cannot give (no sols, a class on one side)
        raise CLIError(f"asas eval: {exc}") from None
    out = write_outputs(metrics, args.out, to_dict(cfg))
    print((out / "table.md").read_text())
    print(f"asas eval: wrote {out / 'metrics.json'}, table.md, confusion_*.png, tensorboard/")
    return 0
