"""A grid with ``proposals: true`` (issue 16 item 1): drift-ablate diagnoses every cell's
proposals (adding them to cells done before), and drift-report turns them into tables and
figures that ``--from-data`` rebuilds byte for byte."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from drift.data.cache import SceneCache
from drift.data.predictions import save_predictions
from drift.errors import ConfigError
from drift.experiments.grid.ablate import run_grid
from drift.experiments.grid.grid import load_grid
from drift.experiments.runs import Splits
from tests.test_proposal_diagnostics import fake_proposals

GRID = """\
name: diag
title: Diagnostics test
kind: comparison
reference: cv
split: test
proposals: true
cells:
  - {name: fake, label: Perturbed constant velocity, agent: constant_velocity}
  - {name: cv, label: Constant velocity, agent: constant_velocity}
"""


def test_proposals_key_is_a_boolean(tmp_path: Path) -> None:
    path = tmp_path / "g.yaml"
    path.write_text(GRID.replace("proposals: true", "proposals: 'yes'"))
    with pytest.raises(ConfigError, match="proposals: expected true or false"):
        load_grid(path)
    path.write_text(GRID.replace("proposals: true\n", ""))
    assert load_grid(path).proposals is False


def test_done_cells_get_diagnostics_and_the_report_shows_them(
    scored_cache: Path, tmp_path: Path
) -> None:
    from drift.experiments.report.build import build_report, build_report_from_data

    grid_file = tmp_path / "diag.yaml"
    grid_file.write_text(GRID.replace("proposals: true\n", ""))
    splits = Splits(train=scored_cache, val=None, test=scored_cache)
    runs = tmp_path / "runs"
    experiment = run_grid(load_grid(grid_file), "smoke", [0], runs, splits, progress=False)
    fake = experiment / "fake" / "seed_0"
    summary = json.loads((fake / "summary.json").read_text())
    assert "proposals" not in summary  # the grid did not ask for them
    # the cell's predictions get a proposal set (as a trained DRIFT cell's have)
    tokens, poses, proposals, alpha = fake_proposals(SceneCache(scored_cache))
    save_predictions(fake / "predictions" / "test.npz", tokens, poses, proposals=proposals,
                     proposal_alpha=alpha)  # fmt: skip
    scores_before = (fake / "scores" / "test" / "scores_pdms.csv").read_bytes()

    grid_file.write_text(GRID)  # now the grid asks: the done cells are diagnosed, not rerun
    run_grid(load_grid(grid_file), "smoke", [0], runs, splits, progress=False)
    summary = json.loads((fake / "summary.json").read_text())
    assert summary["proposals"]["proposals"] == 5 and summary["proposals"]["scenes"] == 12
    assert (fake / "proposals" / "test" / "proposals.csv").exists()
    assert (fake / "scores" / "test" / "scores_pdms.csv").read_bytes() == scores_before
    cv = json.loads((experiment / "cv" / "seed_0" / "summary.json").read_text())
    assert cv["proposals"] is None  # constant velocity has no proposal set

    out = tmp_path / "reports"
    build_report(experiment, out)
    name = "diag-smoke"  # the experiment of a non-default profile (ablate.experiment_name)
    report = (out / f"{name}.md").read_text()
    assert "every proposal scored" in report and "diversity per α group" in report
    assert "| Perturbed constant velocity | 5 |" in report
    assert "| Constant velocity | 5 |" not in report  # no proposals, no diagnostics row
    assert (out / "figures" / f"{name}_oracle_final.png").stat().st_size > 0
    assert (out / "figures" / f"{name}_diversity_alpha.png").stat().st_size > 0
    rebuilt = tmp_path / "rebuilt"
    build_report_from_data(out / "data" / f"{name}.json.xz", rebuilt)
    for suffix in (".md", ".tex", ".csv"):
        assert (rebuilt / f"{name}{suffix}").read_bytes() == (out / f"{name}{suffix}").read_bytes()


def test_report_data_of_a_summary_with_nan_is_strict_json(tmp_path: Path) -> None:
    """K = 1 diagnostics have NaN pairwise distances in summary.json: the report data writes
    them as null (proposal_count's k1 cell crashed drift-report before)."""
    from drift.experiments.report.experiment import CellRuns, Experiment
    from drift.experiments.report.report_data import experiment_data, write_experiment_data

    cell = CellRuns(name="k1", label="1", privileged=False, x=1)
    cell.summaries[0] = {"proposals": {"columns": {"pairwise_ade": {"mean": float("nan")}}}}
    record = {"grid": {"cells": [{"name": "k1"}]}}
    data = experiment_data(Experiment(tmp_path, "x", record, [cell]), [])
    path = write_experiment_data(data, tmp_path / "x.json.xz")
    assert path.exists()
    assert data["cells"][0]["seeds"]["0"]["summary"]["proposals"]["columns"] == {
        "pairwise_ade": {"mean": None}
    }
