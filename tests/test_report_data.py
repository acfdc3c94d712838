"""Report data files and the seed-aware statistics of the tables (issue 12, items 3 and 4)."""

from __future__ import annotations

import csv
import io
import json
import lzma
from pathlib import Path

import numpy as np
import pytest

from drift.experiments.report.build import build_report, build_report_from_data
from drift.experiments.report.stats import align_seeds, hierarchical_ci, paired_difference, seed_sd
from drift.scoring.evaluate import EPDMS_COLUMNS, PDMS_COLUMNS, bootstrap_ci

SCENES = 60


def _scores_csv(path: Path, tokens: list[str], score: np.ndarray, columns: tuple) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["token", "valid", *columns, "score"])
    for i, token in enumerate(tokens):
        values = [1.0 if c != "two_frame_extended_comfort" or i % 7 else float("nan")
                  for c in columns]  # fmt: skip
        writer.writerow([token, True, *values, float(score[i])])
    writer.writerow(["average", True, *([0.0] * len(columns)), float(score.mean())])
    path.write_text(buffer.getvalue())


def make_experiment(root: Path, seeds: list[int], offsets: dict[str, float]) -> Path:
    """A component-table-like experiment folder with per-scene scores (no training)."""
    rng = np.random.default_rng(0)
    tokens = [f"{i:016x}" for i in range(SCENES)]
    difficulty = rng.uniform(0.3, 0.9, SCENES)
    cells = [{"name": n, "label": n.upper()} for n in offsets] + [
        {"name": "cv", "label": "CV", "agent": "constant_velocity"}
    ]
    grid = {"name": "toy", "kind": "ablation", "reference": "full", "split": "test",
            "cells": cells}  # fmt: skip
    experiment = root / "toy"
    experiment.mkdir(parents=True)
    (experiment / "grid.json").write_text(json.dumps(
        {"grid": grid, "profile": "smoke", "seeds": seeds, "overrides": []}))  # fmt: skip
    env = {"git_sha": "0123456789abcdef", "device": "cpu", "cpu_count": 2, "path": "/x"}
    for name, offset in [*offsets.items(), ("cv", -0.4)]:
        agent = name == "cv"
        for seed in [0] if agent else seeds:
            seed_dir = experiment / name / f"seed_{seed}"
            noise = 0.0 if agent else 0.03 * seed
            score = np.clip(difficulty + offset + noise + rng.normal(0, 0.05, SCENES), 0, 1)
            for file, columns in (("scores_pdms.csv", PDMS_COLUMNS),
                                  ("scores_epdms.csv", EPDMS_COLUMNS)):  # fmt: skip
                _scores_csv(seed_dir / "scores" / "test" / file, tokens, score, columns)
            budget = None if agent else {"stage1_epochs": 0 if "dec" in name else 1,
                                         "stage2_epochs": 2, "encoder_epochs": 2}  # fmt: skip
            (seed_dir / "cell.json").write_text(json.dumps(
                {"agent": "constant_velocity" if agent else None, "budget": budget,
                 "environment": env, "train_run": "/somewhere/local"}))  # fmt: skip
            (seed_dir / "summary.json").write_text(json.dumps(
                {"cell": name, "seed": seed, "split": "test",
                 "pdms": {"scenes": SCENES}, "epdms": {"scenes": SCENES}}))  # fmt: skip
    return experiment


def test_tables_are_rebuilt_byte_for_byte_from_the_data_file(tmp_path: Path) -> None:
    experiment = make_experiment(tmp_path / "runs", [0, 1, 2], {"full": 0.0, "no_dec": -0.05})
    written = build_report(experiment, tmp_path / "reports", figures=False)
    data = tmp_path / "reports" / "data" / "toy.json.xz"
    assert data in written
    stored = json.loads(lzma.decompress(data.read_bytes()))
    assert "/somewhere/local" not in json.dumps(stored)  # local paths stay out of reports/
    tables = {p.suffix: p.read_bytes() for p in written if p.stem == "toy" and p != data}
    rebuilt = build_report_from_data(data, tmp_path / "again")
    assert {p.suffix: p.read_bytes() for p in rebuilt} == tables
    # and from the data alone: the runs may be gone
    import shutil

    shutil.rmtree(tmp_path / "runs")
    rebuilt = build_report_from_data(data, tmp_path / "third")
    assert {p.suffix: p.read_bytes() for p in rebuilt} == tables
    text = tables[".md"].decode()
    assert "| Variant | Epochs (s1 + s2) | Encoder epochs | Seeds |" in text
    assert "| NO_DEC | 0 + 2 | 2 | 3 |" in text and "| CV | – | – | – |" in text
    assert "two-stage percentile bootstrap" in text


def test_from_data_cli_and_a_damaged_file(tmp_path: Path) -> None:
    from drift.cli.report import main
    from drift.errors import DriftError

    experiment = make_experiment(tmp_path / "runs", [0], {"full": 0.0, "no_dec": -0.05})
    build_report(experiment, tmp_path / "reports", figures=False)
    assert main(["--from-data", str(tmp_path / "reports" / "data"), "--out",
                 str(tmp_path / "out")]) == 0  # fmt: skip
    assert (tmp_path / "out" / "toy.md").read_bytes() == (
        tmp_path / "reports" / "toy.md").read_bytes()  # fmt: skip
    bad = tmp_path / "bad.json.xz"
    bad.write_bytes(b"not xz")
    with pytest.raises(DriftError, match="not a readable report data file"):
        build_report_from_data(bad, tmp_path / "out")


def test_robustness_csv_keeps_its_metric_column(tmp_path: Path) -> None:
    """The metadata no longer overwrites a row's own `metric` value (issue 12 G)."""
    from drift.experiments.report.experiment import load_experiment
    from drift.experiments.report.render import csv_text
    from drift.experiments.report.tables import robustness_table

    experiment = make_experiment(tmp_path / "runs", [0], {"full": 0.0, "other": -0.1})
    loaded = load_experiment(experiment)
    from drift.experiments.report.tables import metadata

    rows = list(csv.DictReader(io.StringIO(csv_text([robustness_table(loaded)],
                                                    metadata(loaded)))))  # fmt: skip
    assert {r["metric"] for r in rows if r["metric"]} == {"PDMS", "EPDMS"}


def test_one_seed_is_the_scene_bootstrap() -> None:
    values = np.random.default_rng(3).uniform(0, 1, (1, 400))
    assert hierarchical_ci(values) == bootstrap_ci(values[0])


def test_seed_resampling_widens_the_interval_when_seeds_disagree() -> None:
    rng = np.random.default_rng(4)
    scenes = rng.uniform(0, 1, 400)
    agree = np.stack([scenes, scenes, scenes])
    disagree = np.stack([scenes - 0.05, scenes, scenes + 0.05])
    low_a, high_a = hierarchical_ci(agree)
    low_d, high_d = hierarchical_ci(disagree)
    assert low_a < scenes.mean() < high_a
    assert high_d - low_d > 1.5 * (high_a - low_a)
    assert seed_sd(disagree) == pytest.approx(0.05)
    assert np.isnan(seed_sd(agree[:1]))


def test_paired_difference_over_seeds_and_scenes() -> None:
    rng = np.random.default_rng(5)
    reference = rng.uniform(0, 1, (3, 300))
    diff, low, high = paired_difference(reference + 0.02, reference)
    assert (
        diff == pytest.approx(0.02) and low == pytest.approx(0.02) and high == pytest.approx(0.02)
    )
    # a difference that depends on the training seed: the interval spans the seeds' spread
    row = reference + np.array([[0.0], [0.02], [0.04]])
    diff, low, high = paired_difference(row, reference)
    assert diff == pytest.approx(0.02) and low < 0.012 and high > 0.028


def test_align_seeds_broadcasts_agents_only() -> None:
    a = {0: np.zeros(3), 1: np.ones(3), 2: np.ones(3)}
    agent = {0: np.full(3, 0.5)}
    row, ref = align_seeds(agent, a, row_fixed=True)
    assert row.shape == ref.shape == (3, 3)
    row, ref = align_seeds({0: np.zeros(3)}, a)  # a trained row with one seed done: seed 0 only
    assert row.shape == (1, 3)
