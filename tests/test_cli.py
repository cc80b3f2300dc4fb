"""The `asas` command line: --help everywhere, info, one-line errors."""

import argparse

import pytest

from asas_torch.cli import build_parser, main


def _all_subcommand_paths(parser, prefix=()):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield prefix + (name,)
                yield from _all_subcommand_paths(sub, prefix + (name,))


SUBCOMMANDS = list(_all_subcommand_paths(build_parser()))


def test_top_level_help(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "demo" in out and "info" in out


@pytest.mark.parametrize("path", SUBCOMMANDS, ids=[" ".join(p) for p in SUBCOMMANDS])
def test_every_subcommand_has_help(path, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*path, "--help"])
    assert exc.value.code == 0
    assert "usage: asas " + " ".join(path) in capsys.readouterr().out


def test_info_prints_versions_and_config(capsys):
    assert main(["info", "--set", "classifier.k=7"]) == 0
    out = capsys.readouterr().out
    assert "torch" in out and "checkpoints:" in out and "k: 7" in out


def test_bad_override_is_one_line_error(capsys):
    assert main(["info", "--set", "classifier.k=seven"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "classifier.k" in err[0] and "integer" in err[0]
