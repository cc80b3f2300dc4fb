"""The house rules of the package that import-linter does not check
(docs/DEVELOPING.md, "Layout" and "Layers"): no module imports another
package's private names, and a module longer than about 450 lines says at
its top why it is one module."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "asas_torch"

#: "About 450 lines": a module may run a little over before it needs a reason.
MAX_LINES = 470
#: The phrase a long module's docstring uses to give its reason.
REASON = "Why one module"


def _modules():
    return sorted(PACKAGE.rglob("*.py"))


def _package_of(dotted: str) -> str:
    """``asas_torch.data.pds`` -> ``data``; top-level modules are their own package."""
    parts = dotted.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def _dotted(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def private_imports(path: Path) -> list[str]:
    """``module: name`` for each private name ``path`` imports from another package."""
    here = _package_of(_dotted(path))
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("asas_torch."):
            there = _package_of(node.module)
            for alias in node.names:
                if alias.name.startswith("_") and not alias.name.startswith("__") and there != here:
                    found.append(f"{node.module}: {alias.name}")
        if isinstance(node, ast.Import):
            for alias in node.names:
                parts = alias.name.split(".")
                if parts[0] == "asas_torch" and any(p.startswith("_") and not p.startswith("__") for p in parts) \
                        and _package_of(alias.name) != here:
                    found.append(alias.name)
    return found


def test_the_rule_finds_a_private_import(tmp_path):
    # The checker itself: a cross-package private import is found, a
    # same-package one and a dunder are not.
    pkg = tmp_path / "asas_torch" / "pipeline"
    pkg.mkdir(parents=True)
    mod = pkg / "x.py"
    mod.write_text("from asas_torch.descriptors.hog import _gradients\n"
                   "from asas_torch.pipeline.risk import _np\n"
                   "from asas_torch import __version__\n")
    global PACKAGE
    saved, PACKAGE = PACKAGE, tmp_path / "asas_torch"
    try:
        assert private_imports(mod) == ["asas_torch.descriptors.hog: _gradients"]
    finally:
        PACKAGE = saved


def test_no_module_imports_another_packages_private_names():
    offenders = {str(p.relative_to(PACKAGE)): private_imports(p) for p in _modules()}
    assert {k: v for k, v in offenders.items() if v} == {}


def test_long_modules_say_why_they_are_one_module():
    long_without_reason = []
    for path in _modules():
        text = path.read_text(encoding="utf-8")
        n = text.count("\n")
        if n > MAX_LINES:
            doc = ast.get_docstring(ast.parse(text)) or ""
            if REASON not in doc:
                long_without_reason.append(f"{path.relative_to(PACKAGE)} ({n} lines)")
    assert long_without_reason == []
