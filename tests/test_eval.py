"""drift-predict and drift-eval end to end on a small embedded cache with metric-cache fields."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drift.data.build import ANNOTATE_HOOK, build_cache
from drift.data.cache import SceneCache
from drift.data.predictions import load_predictions
from drift.scoring.evaluate import EPDMS_COLUMNS, PDMS_COLUMNS, bootstrap_ci
from tests.conftest import tiny_synth_config

CURATION_OFF = {
    "metric_cache": True,
    "enabled": False,
    "drop_human_failures": True,
    "cv_max_pdms": 0.9,
}


@pytest.fixture(scope="module")
def scored_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("eval") / "test"
    build_cache(
        "synth",
        "test",
        12,
        0,
        out,
        64,
        tiny_synth_config(shard_size=12),
        1,
        False,
        ANNOTATE_HOOK,
        CURATION_OFF,
    )
    return out


def cli(module: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=600
    )


def test_every_scene_has_pdm_closed_fields(scored_cache: Path) -> None:
    for scene in SceneCache(scored_cache):
        assert scene.extras["pdm_states"].shape == (51, 11)
        assert scene.extras["pdm_centerline"].shape[1] == 3
        assert set(scene.extras["pdm_route_lane_ids"])


@pytest.mark.parametrize("agent", ["human", "constant_velocity", "pdm_closed"])
def test_predict_then_eval_writes_navsim_columns(
    scored_cache: Path, tmp_path: Path, agent: str
) -> None:
    preds = tmp_path / "preds.npz"
    result = cli(
        "drift.cli.predict",
        "--agent",
        agent,
        "--scenes",
        str(scored_cache),
        "--out",
        str(preds),
        "--no-progress",
    )
    assert result.returncode == 0, result.stderr
    arrays = load_predictions(preds)
    assert arrays["poses"].shape == (12, 8, 3) and arrays["poses"].dtype == np.float32
    out = tmp_path / "scores"
    result = cli(
        "drift.cli.eval",
        "--scenes",
        str(scored_cache),
        "--predictions",
        str(preds),
        "--out",
        str(out),
        "--workers",
        "2",
        "--no-progress",
    )
    assert result.returncode == 0, result.stderr
    with open(out / "scores_pdms.csv") as handle:
        rows = list(csv.reader(handle))
    assert rows[0] == ["", "token", "valid", *PDMS_COLUMNS, "score"]  # navsim.md §5.3 [v1]
    assert rows[-1][1] == "average" and len(rows) == 12 + 2
    with open(out / "scores_epdms.csv") as handle:
        rows2 = list(csv.reader(handle))
    assert (
        rows2[0] == ["token", "valid", *EPDMS_COLUMNS, "score"]
        and rows2[-1][0] == "average_all_frames"
    )
    summary = json.loads((out / "summary.json").read_text())
    for name in ("pdms", "epdms"):
        s = summary[name]
        assert s["scenes"] == 12 and 0.0 <= s["score"] <= 1.0
        assert s["score_ci95"][0] <= s["score"] <= s["score_ci95"][1]
    scores = [float(r[-1]) for r in rows[1:-1]]
    assert np.isclose(np.mean(scores), summary["pdms"]["score"])  # PDMS per scene, then averaged
    if agent == "human":
        assert summary["pdms"]["submetrics"]["no_at_fault_collisions"] >= 0.9


def _write(path: Path, **arrays: np.ndarray) -> Path:
    np.savez(path, **arrays)
    return path


def test_bad_predictions_are_refused_with_one_line(scored_cache: Path, tmp_path: Path) -> None:
    tokens = np.array(SceneCache(scored_cache).tokens)
    good = np.zeros((len(tokens), 8, 3), np.float32)
    nan = good.copy()
    nan[3, 2, 0] = np.nan
    cases = {
        "shape": _write(tmp_path / "shape.npz", tokens=tokens, poses=good[:, :6]),
        "nan": _write(tmp_path / "nan.npz", tokens=tokens, poses=nan),
        "duplicate": _write(
            tmp_path / "dup.npz", tokens=np.r_[tokens[:-1], tokens[:1]], poses=good
        ),
        "unknown": _write(
            tmp_path / "unknown.npz", tokens=np.r_[tokens[:-1], ["0123456789abcdef"]], poses=good
        ),
        "missing": _write(tmp_path / "missing.npz", tokens=tokens[:-2], poses=good[:-2]),
    }
    for name, path in cases.items():
        out = tmp_path / f"out_{name}"
        result = cli(
            "drift.cli.eval",
            "--scenes",
            str(scored_cache),
            "--predictions",
            str(path),
            "--out",
            str(out),
            "--no-progress",
        )
        assert result.returncode == 2, (name, result.stderr)
        lines = result.stderr.strip().splitlines()
        assert (
            len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in result.stderr
        ), (name, result.stderr)
        assert not out.exists(), name


def test_allow_missing_scores_them_invalid_zero(scored_cache: Path, tmp_path: Path) -> None:
    tokens = np.array(SceneCache(scored_cache).tokens)
    path = _write(
        tmp_path / "missing.npz",
        tokens=tokens[:-2],
        poses=np.zeros((len(tokens) - 2, 8, 3), np.float32),
    )
    out = tmp_path / "out"
    result = cli(
        "drift.cli.eval",
        "--scenes",
        str(scored_cache),
        "--predictions",
        str(path),
        "--out",
        str(out),
        "--allow-missing",
        "--metrics",
        "pdms",
        "--no-progress",
    )
    assert result.returncode == 0, result.stderr
    with open(out / "scores_pdms.csv") as handle:
        rows = {r[1]: r for r in csv.reader(handle)}
    for token in tokens[-2:]:
        assert rows[token][2] == "False" and float(rows[token][-1]) == 0.0
    assert rows["average"][2] == "False"


def test_bootstrap_interval_is_seeded_and_covers_the_mean() -> None:
    values = np.random.default_rng(1).random(200)
    low, high = bootstrap_ci(values)
    assert low < values.mean() < high and (low, high) == bootstrap_ci(values)
