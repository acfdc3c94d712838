"""Names that become paths (issue 13 item 2): grid, cell, experiment, study and split names pass
one strict check, so nothing is written outside the directories the user named."""

from __future__ import annotations

from pathlib import Path

import pytest

from drift.cli import run
from drift.errors import ConfigError
from drift.names import path_name
from tests.test_bad_input import snapshot

BAD = [".", "..", ".hidden", "a/b", "a\\b", "/abs", "-rf", "a b", "a\n", "", "é", "x" * 129]
GOOD = ["full", "component_table", "a.b", "no-road", "_x", "A1", "x" * 128]


@pytest.mark.parametrize("name", BAD)
def test_path_name_refuses(name: str) -> None:
    with pytest.raises(ConfigError) as info:
        path_name(name, "cell name")
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("name", GOOD)
def test_path_name_accepts(name: str) -> None:
    assert path_name(name, "cell name") == name


def _grid(tmp_path: Path, grid_name: str, cell_name: str) -> Path:
    path = tmp_path / "grid.yaml"
    path.write_text(f"name: '{grid_name}'\ncells:\n  - {{name: '{cell_name}'}}\n")
    return path


@pytest.mark.parametrize(
    ("grid_name", "cell_name", "message"),
    [
        ("..", "full", "grid name '..'"),
        (".", "full", "grid name '.'"),
        (".hidden", "full", "grid name '.hidden'"),
        ("ok", "..", "cell name '..'"),
        ("ok", ".", "cell name '.'"),
        ("ok", ".x", "cell name '.x'"),
    ],
)
def test_dot_names_are_refused_and_nothing_is_written_outside_runs(
    grid_name: str, cell_name: str, message: str, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """drift-ablate --profile cpu (experiment folder = the grid name) with a `..` grid or cell:
    exit 2, one line, and the parent of --runs (here tmp_path) is untouched."""
    from drift.cli.ablate import main as ablate_main

    grid = _grid(tmp_path, grid_name, cell_name)
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    runs = tmp_path / "area" / "runs"
    runs.mkdir(parents=True)
    before = snapshot(tmp_path)
    argv = ["--grid", str(grid), "--profile", "cpu", "--train-scenes", str(scenes),
            "--test-scenes", str(scenes), "--runs", str(runs), "--reports",
            str(tmp_path / "area" / "reports"), "--no-progress", "--jobs", "1"]  # fmt: skip
    assert run(ablate_main, argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and message in err, err
    assert snapshot(tmp_path) == before
    assert not any(runs.iterdir()) and not (tmp_path / "area" / "reports").exists()


def test_experiment_name_is_checked_for_grids_built_in_code(tmp_path: Path) -> None:
    """A Grid made by library code (not load_grid) still cannot name a folder `..`."""
    from drift.experiments.grid.ablate import experiment_name
    from drift.experiments.grid.grid import Cell, Grid

    grid = Grid("..", "t", "ablation", None, "test", (Cell("a", "a"),), tmp_path / "g.yaml")
    with pytest.raises(ConfigError, match="experiment name"):
        experiment_name(grid, "cpu")


@pytest.mark.parametrize("name", ["..", "a/../b", "./x", "a/.hidden", "a//b", "/abs"])
def test_study_names_are_refused(name: str) -> None:
    from drift.experiments.sweep.space import check_study_name, parse_space

    with pytest.raises(ConfigError):
        check_study_name(name)
    space = {"name": name, "kind": "training", "overrides": ["train.lr=${a}"],
             "params": {"a": {"type": "float", "low": 0.001, "high": 0.01}}}  # fmt: skip
    with pytest.raises(ConfigError, match="name"):
        parse_space(space)


def test_study_names_with_parts_are_kept() -> None:
    from drift.experiments.sweep.space import check_study_name

    assert check_study_name("group/alpha_mix.v2") == "group/alpha_mix.v2"


def test_split_name_becomes_a_folder_and_is_checked() -> None:
    from drift.config import load_config

    with pytest.raises(ConfigError, match=r"data.splits\[0\].split '\.\./x'"):
        load_config("cpu", ["data.splits=[{split: ../x, scenes: 5, seed: 0}]"])
