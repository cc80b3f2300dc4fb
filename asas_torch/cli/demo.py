"""``asas demo``: the whole system on the embedded synthetic default.

The steps live in :mod:`asas_torch.demo` (typed, in order). The data is the
procedural Mars-like generator (synthetic, documented in README.md), so a
fresh machine needs no downloads.
"""

from __future__ import annotations

import argparse
import time

from asas_torch.cli import add_config_options, output_folder, resolve_config


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the whole system on the embedded synthetic default")
    add_config_options(p)
    p.add_argument("--out", default="asas_demo", help="output directory (default: ./asas_demo)")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic archive (default 0)")
    p.add_argument("--quick", action="store_true", help="a smaller archive (for tests)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # Imported here so `asas --help` does not import torch.
    from asas_torch.demo import run_demo

    cfg = resolve_config(args)
    out = output_folder(args.out)
    t0 = time.perf_counter()
    print(f"asas demo: writing to {out.resolve()}")
    run_demo(out, cfg, seed=args.seed, quick=args.quick)
    print(f"asas demo: done in {time.perf_counter() - t0:.1f}s; outputs in {out.resolve()}")
    return 0
