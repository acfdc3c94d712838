"""The scorer's layout (issue 14): one metric table, one aggregation, one angle wrap, one box-corner
function, one set of vehicle constants, and modules / functions of a readable size."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCORING = ROOT / "drift" / "scoring"


def _sources(*dirs: str) -> dict[Path, str]:
    return {p: p.read_text() for d in dirs for p in (ROOT / d).rglob("*.py")}


def test_scoring_modules_and_functions_stay_readable() -> None:
    for path, text in _sources("drift/scoring").items():
        lines = len(text.splitlines())
        assert lines <= 600, f"{path}: {lines} lines"
        if lines > 400:
            # the same rule as tests/test_layout.py ("Over 400 lines because ..." / "Why over 400
            # lines: ...")
            doc = ast.get_docstring(ast.parse(text)) or ""
            assert re.search(r"(over|about) 400 lines", doc, re.IGNORECASE), path
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                size = node.end_lineno - node.lineno + 1
                assert size <= 120, f"{path}:{node.lineno} {node.name} is {size} lines"


def test_no_scoring_module_imports_another_modules_private_name() -> None:
    for path, text in _sources("drift/scoring").items():
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("drift"):
                private = [a.name for a in node.names if a.name.startswith("_")]
                assert not private, f"{path}: imports {private} from {node.module}"
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
                if node.value.id == "M" and node.attr.startswith("_"):
                    raise AssertionError(f"{path}: uses M.{node.attr}")


def test_one_angle_wrap_one_box_corner_function_one_set_of_vehicle_constants() -> None:
    sources = _sources("drift", "components")
    geometry = ROOT / "drift" / "data" / "geometry.py"
    scene = ROOT / "drift" / "data" / "scene.py"
    for path, text in sources.items():
        if path != geometry:
            assert "arctan2(np.sin" not in text, f"{path}: an angle wrap of its own"
            assert not re.search(r"% \(?_?(2\.?0? \* np\.pi|TWO_PI)", text), f"{path}: a wrap"
            if re.search(r"^def \w*(box|ego)_?(corners|coords|rings)\b", text, re.M):
                assert "box_corners(" in text, f"{path}: box corners of its own"
            assert "half_pi" not in text, f"{path}: nuPlan's corner arithmetic of its own"
        if path != scene:
            for name in ("EGO_WIDTH", "EGO_FRONT_LENGTH", "EGO_REAR_LENGTH", "WHEEL_BASE"):
                assert not re.search(rf"^{name} = \d", text, re.M), f"{path}: defines {name}"


def test_box_corners_follow_the_documented_order() -> None:
    from drift.data.geometry import CORNER_ORDER, box_corners

    assert CORNER_ORDER == ("front_left", "rear_left", "rear_right", "front_right")
    # a 4 m × 2 m box at (10, 5) heading +90°: front is +y, left is −x
    corners = box_corners(np.array([[10.0, 5.0, np.pi / 2, 4.0, 2.0]]))[0]
    np.testing.assert_allclose(corners, [[9, 7], [9, 3], [11, 3], [11, 7]], atol=1e-12)


def test_both_paths_read_one_metric_table() -> None:
    """Weights, multipliers and column orders are spelled only in keys.py; the aggregation only
    in aggregate.py."""
    for path, text in _sources("drift/scoring").items():
        if path.name in ("keys.py",):
            continue
        assert not re.search(
            r"^(V1_WEIGHTS|V2_WEIGHTS|V2_MULTIPLIERS|(PDMS|EPDMS)_COLUMNS) = ", text, re.M
        ), path
        if path.name != "aggregate.py":
            assert "PROGRESS_THRESHOLD_M = " not in text, path
            assert "sum(V1_WEIGHTS.values())" not in text, path
            assert "sum(V2_WEIGHTS.values())" not in text, path
