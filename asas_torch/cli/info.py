"""``asas info``: versions, the resolved config, where checkpoints are."""

from __future__ import annotations

import argparse
import platform
from importlib import metadata
from pathlib import Path

from asas_torch.cli import add_config_options, resolve_config

PACKAGES = ["torch", "numpy", "scipy", "scikit-image", "scikit-learn", "pillow", "pdr", "matplotlib", "pandas"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="versions, resolved config and checkpoint locations")
    add_config_options(p)
    p.add_argument("--checkpoints", default="checkpoints", help="checkpoint folder (default: ./checkpoints)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import yaml

    from asas_torch import __version__
    from asas_torch.config import to_dict

    print(f"asas-torch {__version__}  (Python {platform.python_version()}, {platform.machine()})")
    for name in PACKAGES:
        try:
            version = metadata.version(name)
        except metadata.PackageNotFoundError:
            version = "not installed"
        print(f"  {name:<14} {version}")
    import torch

    print(f"  torch threads  {torch.get_num_threads()}")
    ckpt = Path(args.checkpoints)
    found = sorted(p.name for p in ckpt.glob("*")) if ckpt.is_dir() else []
    print(f"checkpoints: {ckpt.resolve()} ({', '.join(found) if found else 'none'})")
    print("config:")
    print(yaml.safe_dump(to_dict(resolve_config(args)), sort_keys=False).rstrip().replace("\n", "\n  ").join(["  ", ""]))
    return 0
