"""``asas demo``: the whole system on the embedded synthetic default.

Each step is a function ``step(ctx) -> None`` that writes under ``ctx.out`` and
prints a short line; they run in the order of :data:`STEPS`. The data is the
procedural Mars-like generator (synthetic, documented in README.md), so a
fresh machine needs no downloads.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field
from pathlib import Path

from asas_torch.cli import add_config_options, resolve_config


@dataclass
class DemoContext:
    out: Path
    config: object
    seed: int = 0
    quick: bool = False
    #: What earlier steps produced, for later ones (paths, objects).
    results: dict = field(default_factory=dict)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the whole system on the embedded synthetic default")
    add_config_options(p)
    p.add_argument("--out", default="asas_demo", help="output directory (default: ./asas_demo)")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic archive (default 0)")
    p.add_argument("--quick", action="store_true", help="a smaller archive (for tests)")
    p.set_defaults(func=run)


def _steps():
    # Imported here so `asas --help` does not import torch.
    from asas_torch.classify.demo_steps import build_library, classify_archive
    from asas_torch.data.demo_steps import make_archive
    from asas_torch.pipeline.demo_steps import drive_and_report
    from asas_torch.traffic.demo_steps import sled_test_replay

    return [make_archive, build_library, classify_archive, sled_test_replay, drive_and_report]


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ctx = DemoContext(out=out, config=resolve_config(args), seed=args.seed, quick=args.quick)
    t0 = time.perf_counter()
    print(f"asas demo: writing to {out.resolve()}")
    for step in _steps():
        t = time.perf_counter()
        step(ctx)
        print(f"  [{step.__module__.rsplit('.', 1)[-1]}.{step.__name__}] {time.perf_counter() - t:.1f}s")
    print(f"asas demo: done in {time.perf_counter() - t0:.1f}s; outputs in {out.resolve()}")
    return 0
