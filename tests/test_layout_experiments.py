"""drift/experiments is orchestration in packages of readable size (issue 14 item 4).

These checks read the source, so they fail the moment a module outgrows its seams again: no
module over 600 lines, none over 400 without a docstring that says why, no function over 120
lines, and drift/data names no scorer (the build-time curation hook is wired by
drift/experiments/splits.py, which passes the function itself, never a "module:name" string).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENTS = sorted((ROOT / "drift" / "experiments").rglob("*.py"))
PACKAGES = ("grid", "sweep", "report", "bench")


def _rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


def test_experiments_is_split_into_its_packages() -> None:
    base = ROOT / "drift" / "experiments"
    for name in PACKAGES:
        assert (base / name / "__init__.py").is_file(), f"drift/experiments/{name}/ is missing"
    assert (base / "splits.py").is_file()
    flat = {p.name for p in base.glob("*.py")}
    assert flat <= {"__init__.py", "splits.py", "runs.py", "predict.py"}, sorted(flat)


@pytest.mark.parametrize("path", EXPERIMENTS, ids=_rel)
def test_module_size_and_why(path: Path) -> None:
    source = path.read_text()
    lines = source.count("\n")
    assert lines <= 600, f"{_rel(path)}: {lines} lines (at most 600)"
    if lines > 400:
        doc = ast.get_docstring(ast.parse(source)) or ""
        assert "lines" in doc.lower(), f"{_rel(path)}: {lines} lines and no docstring says why"


@pytest.mark.parametrize("path", EXPERIMENTS, ids=_rel)
def test_no_function_over_120_lines(path: Path) -> None:
    long = [
        f"{node.name} ({node.end_lineno - node.lineno + 1})"
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)
        and node.end_lineno - node.lineno + 1 > 120
    ]
    assert not long, f"{_rel(path)}: functions over 120 lines: {long}"


def test_data_names_no_scorer() -> None:
    for path in sorted((ROOT / "drift" / "data").rglob("*.py")):
        text = path.read_text()
        assert "drift.scoring" not in text, f"{_rel(path)} names the scorer"
    build = (ROOT / "drift" / "data" / "build.py").read_text()
    assert "import_module" not in build, "drift/data/build.py loads its hook by a string name"


def test_build_on_demand_lives_in_splits() -> None:
    from drift.experiments import splits

    for name in ("ensure_splits", "annotation_hook", "split_dir", "data_root", "announce_build"):
        assert callable(getattr(splits, name))
    import drift.data.build as build

    for name in ("ensure_splits", "annotation_hook", "split_dir", "data_root", "announce_build"):
        assert not hasattr(build, name), f"drift.data.build.{name} should live in splits.py"


def test_build_records_the_hook_under_its_old_name(scored_cache: Path) -> None:
    """build.json keeps naming the hook as before the move, so every existing cache (data/,
    others' shared caches) still confirms instead of refusing as "another request"."""
    import json

    from drift.data.build import build_cache
    from drift.experiments.splits import ANNOTATE_HOOK
    from tests.conftest import CURATION_OFF, tiny_synth_config

    request = json.loads((scored_cache / "build.json").read_text())
    assert request["annotate"] == "drift.scoring.curation:annotate"
    again = build_cache(
        "synth", "test", 12, 0, scored_cache, 64, tiny_synth_config(shard_size=12), 1, False,
        ANNOTATE_HOOK, CURATION_OFF,
    )  # fmt: skip
    assert again["annotate"] == "drift.scoring.curation:annotate"
