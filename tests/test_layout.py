"""The layout rules of ARCHITECTURE.md, checked on the source (issue 14 "Done when").

- ``drift/`` never imports ``components`` (it asks a registry);
- no module imports another module's private (``_name``) names;
- no module over 600 lines, and none over 400 without saying why in its docstring
  (a sentence such as "Over 400 lines because ..." / "Why over 400 lines: ...");
- no function over 120 lines.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = sorted([*ROOT.glob("drift/**/*.py"), *ROOT.glob("components/**/*.py")])
MAX_MODULE = 600
EXPLAINED_MODULE = 400
MAX_FUNCTION = 120


def _tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), str(path))


def _rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


def test_core_never_imports_components() -> None:
    offenders = []
    for path in SOURCES:
        if not _rel(path).startswith("drift/"):
            continue
        for node in ast.walk(_tree(path)):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            offenders += [f"{_rel(path)}:{node.lineno} {n}" for n in names
                          if n == "components" or n.startswith("components.")]  # fmt: skip
    assert not offenders, offenders


def test_no_module_imports_another_modules_private_names() -> None:
    offenders = []
    for path in SOURCES:
        for node in ast.walk(_tree(path)):
            if isinstance(node, ast.ImportFrom):
                offenders += [
                    f"{_rel(path)}:{node.lineno} {node.module}.{a.name}"
                    for a in node.names
                    if a.name.startswith("_") and not a.name.startswith("__")
                ]
    assert not offenders, offenders


@pytest.mark.parametrize("path", SOURCES, ids=_rel)
def test_module_size(path: Path) -> None:
    lines = len(path.read_text().splitlines())
    assert lines <= MAX_MODULE, f"{_rel(path)}: {lines} lines (at most {MAX_MODULE})"
    if lines > EXPLAINED_MODULE:
        doc = ast.get_docstring(_tree(path)) or ""
        assert re.search(r"(over|about) 400 lines", doc, re.IGNORECASE), (
            f"{_rel(path)}: {lines} lines and its docstring does not say why it is over 400"
        )


def test_no_function_over_120_lines() -> None:
    long = []
    for path in SOURCES:
        for node in ast.walk(_tree(path)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                size = node.end_lineno - node.lineno + 1
                if size > MAX_FUNCTION:
                    long.append(f"{_rel(path)}:{node.lineno} {node.name} {size} lines")
    assert not long, long
