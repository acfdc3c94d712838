"""drift-predict and drift-eval end to end on a small embedded cache with metric-cache fields."""

from __future__ import annotations

import csv
import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from drift.data.build import build_cache
from drift.data.cache import SceneCache
from drift.data.predictions import load_predictions
from drift.experiments.splits import ANNOTATE_HOOK
from drift.scoring.evaluate import bootstrap_ci
from drift.scoring.keys import EPDMS_COLUMNS, PDMS_COLUMNS
from tests.conftest import in_process, tiny_synth_config

CURATION_OFF = {
    "metric_cache": True,
    "enabled": False,
    "drop_human_failures": True,
    "cv_max_pdms": 0.9,
}


def cli(module: str, *args: str) -> subprocess.CompletedProcess:
    """``python -m MODULE ARGS`` through its main in this process (tests/conftest.py)."""
    return in_process(module, *args)


def test_every_scene_has_pdm_closed_fields(scored_cache: Path) -> None:
    for scene in SceneCache(scored_cache):
        assert scene.extras["pdm_states"].shape == (51, 11)
        assert scene.extras["pdm_states_v2"].shape == (51, 11)  # navsim.md §4.1: v2-ranked
        assert scene.extras["pdm_centerline"].shape[1] == 3
        assert set(scene.extras["pdm_route_lane_ids"])


def test_each_version_scores_against_its_own_reference(scored_cache: Path) -> None:
    """from_scene reads pdm_states for v1 and pdm_states_v2 for v2; a cache built before the
    v2 reference existed is refused for v2 in one line that says to rebuild (never scored
    against the v1 reference), and still scores v1."""
    from drift.errors import CacheError
    from drift.scoring.metric_cache import from_scene

    cache = SceneCache(scored_cache)
    scene = cache.scene(cache.tokens[0])
    layers = cache.map(scene.map_name)
    scene.extras = dict(scene.extras)  # edited below: leave the cache's records alone
    scene.extras["pdm_states_v2"] = scene.extras["pdm_states_v2"].copy()
    scene.extras["pdm_states_v2"][:, 0] += 1.0  # tell the two apart
    for version, key in (("v1", "pdm_states"), ("v2", "pdm_states_v2")):
        np.testing.assert_array_equal(
            from_scene(scene, layers, version).pdm_states, scene.extras[key]
        )
    del scene.extras["pdm_states_v2"]  # the format before the v2 reference
    with pytest.raises(CacheError, match=r"no v2-ranked PDM-Closed reference.*rebuild") as info:
        from_scene(scene, layers, "v2")
    assert "\n" not in str(info.value) and scene.token in str(info.value)
    from_scene(scene, layers, "v1")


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


@pytest.mark.parametrize("path", ["fast", "reference"])
def test_epdms_csv_score_is_the_filtered_final_not_pdm_score(
    scored_cache: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, path: str
) -> None:
    """navsim.md §4.1 / §4.2: the CSV's score is compute_final_scores' EPDMS of the filtered
    sub-scores, not the scorer's pdm_score (which keeps its value from before the filter). The
    scene's metric cache is swapped for a hand-built one where the logged human hits the parked
    car the agent hits too: the filter sets NC and TTC to 1, so the score is 1 (pdm_score 0)."""
    import drift.scoring.metric_cache as metric_cache
    from drift.scoring.evaluate import evaluate, write_scores
    from tests.scoring_scenes import build_cache, straight_trajectory, track

    def hand_built(scene, layers, version="v1"):  # noqa: ANN001, ANN202
        return build_cache(
            version=version,
            agents=[track("parked", 25.0, 0.0)],
            human_trajectory=straight_trajectory(10.0),
            token=scene.token,
        )

    monkeypatch.setattr(metric_cache, "from_scene", hand_built)
    token = SceneCache(scored_cache).tokens[0]
    predictions = {"tokens": np.array([token]), "poses": straight_trajectory(10.0)[None]}
    results = evaluate(
        scored_cache, predictions, ("epdms",), allow_missing=True, progress=False, path=path
    )
    write_scores(tmp_path, results, {})
    with open(tmp_path / "scores_epdms.csv") as handle:
        row = next(r for r in csv.DictReader(handle) if r["token"] == token)
    assert float(row["no_at_fault_collisions"]) == 1.0  # filtered (the agent's own NC is 0)
    assert float(row["time_to_collision_within_bound"]) == 1.0
    assert float(row["score"]) == pytest.approx(1.0, abs=1e-9)


def test_reference_with_workers_scores_on_the_reference_path(
    scored_cache: Path, tmp_path: Path
) -> None:
    """drift-eval --reference --workers 2 on 3 scenes (2 jobs in 2 spawned workers): every scene
    is scored on the reference path (each worker records the path it ran, summary.json lists
    them; the pool was once handed no path and scored on the fast path), with the same rows as
    the reference path in this process."""
    from drift.scoring.evaluate import evaluate

    cache = SceneCache(scored_cache)
    tokens = cache.tokens[:3]
    poses = np.stack([cache.scene(t).human_trajectory() for t in tokens]).astype(np.float32)
    preds = _write(tmp_path / "three.npz", tokens=np.array(tokens), poses=poses)
    out = tmp_path / "scores"
    result = cli(
        "drift.cli.eval", "--scenes", str(scored_cache), "--predictions", str(preds),
        "--out", str(out), "--workers", "2", "--reference", "--allow-missing", "--no-progress",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pdms"]["scored_by"] == summary["epdms"]["scored_by"] == ["reference"]
    expected = evaluate(
        scored_cache, load_predictions(preds), allow_missing=True, progress=False, path="reference"
    )
    for metric, columns in (("pdms", PDMS_COLUMNS), ("epdms", EPDMS_COLUMNS)):
        with open(out / f"scores_{metric}.csv") as handle:
            written = {r["token"]: r for r in csv.DictReader(handle)}
        for row in expected[metric]:
            if row["token"] in tokens:
                assert row["scored_by"] == "reference"
                for key in (*columns, "score"):
                    assert float(written[row["token"]][key]) == pytest.approx(
                        row[key], abs=1e-12, nan_ok=True
                    ), (metric, row["token"], key)


def test_bootstrap_interval_is_seeded_and_covers_the_mean() -> None:
    values = np.random.default_rng(1).random(200)
    low, high = bootstrap_ci(values)
    assert low < values.mean() < high and (low, high) == bootstrap_ci(values)


def test_curated_build_keeps_only_scenes_the_human_passes(tmp_path: Path) -> None:
    """Curation on: every kept scene's logged human has NC = DAC = TTC = 1, the constant-velocity
    agent stays below the threshold, and the manifest records thresholds and the kept fraction."""
    from drift.scoring.curation import reference_scores

    curation = {
        "metric_cache": True,
        "enabled": True,
        "drop_human_failures": True,
        "cv_max_pdms": 0.8,
    }
    out = tmp_path / "curated"
    manifest = build_cache(
        "synth",
        "train",
        6,
        0,
        out,
        64,
        tiny_synth_config(shard_size=6),
        1,
        False,
        ANNOTATE_HOOK,
        curation,
    )
    assert manifest["annotate_config"] == curation
    selection = manifest["selection"]
    assert selection["kept"] == 6 and selection["candidates"] >= 6
    assert 0 < selection["kept_fraction"] <= 1
    cache = SceneCache(out)
    for scene in cache:
        scores = reference_scores(scene, cache.map(scene.map_name))
        assert scores["human_dac"] == 1 and scores["human_nc"] == 1 and scores["human_ttc"] == 1
        assert scores["cv_pdms"] < 0.8


def test_fast_and_reference_paths_agree_on_embedded_scenes(scored_cache: Path) -> None:
    from components.agents.reference import ConstantVelocityAgent
    from drift.scoring.evaluate import evaluate

    cache = SceneCache(scored_cache)
    rng = np.random.default_rng(0)
    tokens, poses = [], []
    for scene in cache:
        for agent in ("human", "cv", "noisy"):
            plan = (
                scene.human_trajectory() if agent != "cv" else ConstantVelocityAgent().plan(scene)
            )
            if agent == "noisy":
                plan = plan + rng.normal(0, 0.5, plan.shape).astype(np.float32)
            tokens.append(scene.token)
            poses.append(plan)
    for k in range(3):  # one predictions set per agent kind
        predictions = {"tokens": np.array(tokens[k::3]), "poses": np.stack(poses[k::3])}
        fast = evaluate(scored_cache, predictions, progress=False, path="fast")
        reference = evaluate(scored_cache, predictions, progress=False, path="reference")
        for metric in ("pdms", "epdms"):
            for a, b in zip(fast[metric], reference[metric], strict=True):
                assert (a["scored_by"], b["scored_by"]) == ("fast", "reference")
                for key, value in b.items():
                    if key == "scored_by":
                        continue
                    if isinstance(value, float) and not np.isnan(value):
                        assert abs(a[key] - value) <= 1e-9, (metric, a["token"], key)
                    else:
                        assert a[key] == value or (np.isnan(a[key]) and np.isnan(value))


@pytest.mark.slow  # ~75 s; test_scene_cache covers worker-count independence of uncurated builds
def test_curated_build_is_deterministic_across_worker_counts(tmp_path: Path) -> None:
    curation = {
        "metric_cache": True,
        "enabled": True,
        "drop_human_failures": True,
        "cv_max_pdms": 0.8,
    }
    hashes = []
    for workers in (1, 2):
        manifest = build_cache(
            "synth", "train", 8, 3, tmp_path / f"w{workers}", 64, tiny_synth_config(shard_size=4),
            workers, False, ANNOTATE_HOOK, curation,
        )  # fmt: skip
        hashes.append(manifest["content_hash"])
    assert hashes[0] == hashes[1]


def test_bench_scenes_need_both_pdm_closed_references(
    scored_cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A cache from before the v2-ranked reference: refused in one line, or completed with
    --add-pdm-closed (both rankings), never scored against the v1 reference for EPDMS."""
    from drift.cli import bench
    from drift.data.cache import SceneCache
    from drift.errors import DriftError

    original = SceneCache.scene

    def without_v2(self: SceneCache, token: str):  # noqa: ANN202
        scene = original(self, token)
        scene.extras.pop("pdm_states_v2", None)
        return scene

    monkeypatch.setattr(SceneCache, "scene", without_v2)
    with pytest.raises(DriftError, match="no \\(or no v2-ranked\\) PDM-Closed fields"):
        bench._from_scenes(str(scored_cache), 1, "human", ("v1", "v2"), False)
    caches, poses = bench._from_scenes(str(scored_cache), 1, "human", ("v1", "v2"), True)
    assert len(caches["v2"]) == 1 and poses.shape == (1, 8, 3)
