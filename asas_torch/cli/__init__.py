"""The ``asas`` command line.

Each subcommand lives in its own module of this package and exposes
``register(subparsers)``, which adds its parser and sets ``func`` (called with
the parsed namespace; it returns an exit code). Heavy imports (torch) happen
inside the command functions so that ``asas --help`` stays instant.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from asas_torch import __version__

#: Subcommand modules, in the order ``asas --help`` lists them.
COMMAND_MODULES = [
    "asas_torch.cli.demo",
    "asas_torch.cli.info",
    "asas_torch.cli.traffic",
    "asas_torch.cli.library",
    "asas_torch.cli.evaluate",
    "asas_torch.cli.index",
    "asas_torch.cli.classify",
    "asas_torch.cli.drive",
]


class CLIError(Exception):
    """An error to show the user as one line, without a traceback."""


def add_config_options(parser: argparse.ArgumentParser) -> None:
    """The ``--config FILE`` and repeatable ``--set KEY=VALUE`` options."""
    parser.add_argument("--config", metavar="FILE", help="YAML config file (default: built-in defaults)")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config field, e.g. --set descriptor.ri=global (repeatable)",
    )


def resolve_config(args: argparse.Namespace):
    """The :class:`~asas_torch.config.Config` named by ``--config``/``--set``."""
    from asas_torch.config import load_config

    return load_config(getattr(args, "config", None), getattr(args, "overrides", []))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="asas",
        description="ASAS-torch: Autonomous Soil Assessment System for planetary rovers "
        "(terrain classification from texture + online slip-vs-slope trafficability).",
    )
    parser.add_argument("--version", action="version", version=f"asas-torch {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from asas_torch.config import ConfigError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (CLIError, ConfigError, FileNotFoundError) as exc:
        print(f"asas {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        # Our own input checks raise ValueError with a message naming the
        # file/field; show it as one line rather than a traceback.
        print(f"asas {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
