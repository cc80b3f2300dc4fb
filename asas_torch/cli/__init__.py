"""The ``asas`` command line.

Each subcommand lives in its own module of this package and exposes
``register(subparsers)``, which adds its parser and sets ``func`` (called with
the parsed namespace; it returns an exit code). Heavy imports (torch) happen
inside the command functions so that ``asas --help`` stays instant.

:func:`main` is the one error boundary of every subcommand (docs/reliability.md):

- expected failures (``CLIError``, ``ConfigError`` and every other
  ``ValueError`` subclass of ours, ``OSError`` such as FileNotFoundError,
  IsADirectoryError, FileExistsError, PermissionError, and
  ``UnicodeDecodeError``) print one line ``asas CMD: error: ...`` to stderr
  and exit 2;
- a closed stdout (``asas ... | head``: BrokenPipeError) is quiet and exits
  141 (128 + SIGPIPE, what a shell reports for a command stopped by a closed
  pipe);
- Ctrl-C prints ``asas CMD: interrupted`` and exits 130;
- anything else is a bug and shows its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path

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


#: Exit codes of :func:`main`.
EXIT_ERROR = 2
EXIT_BROKEN_PIPE = 141
EXIT_INTERRUPTED = 130


def output_folder(path: str | Path, option: str = "--out") -> Path:
    """The output folder ``path``, created if missing (with its parents).

    Raises:
        CLIError: ``path`` (or a parent) exists and is not a folder, or it
            cannot be created; the message names the option and the path.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise CLIError(f"{option} {p}: exists and is not a folder; name a folder (it is created if missing)")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise CLIError(f"{option} {p}: a part of this path is a file, not a folder") from None
    except OSError as exc:
        raise CLIError(f"{option} {p}: cannot create the folder ({exc.strerror or exc})") from None
    return p


def output_file(path: str | Path, option: str = "--out") -> Path:
    """An output file ``path`` that may be written: not a folder, and its
    folder exists or can be created. Checked before any work is done."""
    p = Path(path)
    if p.is_dir():
        raise CLIError(f"{option} {p}: is a folder; name the file to write")
    output_folder(p.parent if str(p.parent) else ".", option=f"{option} {p}: folder")
    return p


def _message(exc: BaseException) -> str:
    """One line for an expected error."""
    if isinstance(exc, UnicodeDecodeError):
        return (f"not UTF-8 text: byte 0x{exc.object[exc.start]:02x} at offset {exc.start} "
                f"({exc.reason})")
    if isinstance(exc, OSError) and exc.strerror and exc.filename is not None:
        name = exc.filename if exc.filename2 is None else f"{exc.filename} -> {exc.filename2}"
        return f"{name}: {exc.strerror}"
    text = str(exc).strip() or type(exc).__name__
    return " ".join(text.splitlines()) if len(text.splitlines()) > 1 else text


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


def _quiet_stdout() -> None:
    """Point stdout at /dev/null so the interpreter's last flush of a closed
    pipe cannot fail again at exit."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):
        pass


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    command = args.command
    for sub in ("traffic_command", "library_command"):
        if getattr(args, sub, None):
            command = f"{command} {getattr(args, sub)}"
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, inside the boundary
        return code
    except BrokenPipeError:
        _quiet_stdout()
        return EXIT_BROKEN_PIPE
    except KeyboardInterrupt:
        print(f"asas {command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (CLIError, ValueError, OSError) as exc:
        # Expected failures: our checks raise ValueError subclasses (ConfigError,
        # LibraryError, ModelFileError, LogError, ...) naming the file/field;
        # OSError covers missing, unreadable, folder-instead-of-file paths;
        # UnicodeDecodeError is a ValueError. One line, exit 2.
        try:
            print(f"asas {command}: error: {_message(exc)}", file=sys.stderr)
        except (OSError, ValueError):
            pass
        return EXIT_ERROR


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
