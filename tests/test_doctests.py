"""The examples in the docstrings run and give what they show (they are
documentation, so they must not rot: issue 12 changed HOG's and GIST's
length from 32 to 24 and the examples with it)."""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest

import asas_torch

MODULES = sorted(m.name for m in pkgutil.walk_packages(asas_torch.__path__, "asas_torch.")
                 if not m.name.endswith("__main__"))


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, verbose=False)
    assert result.failed == 0, f"{name}: {result.failed} of {result.attempted} docstring examples failed"
