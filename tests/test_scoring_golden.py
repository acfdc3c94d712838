"""The project's scorer against NAVSIM's own official outputs (shared/oracle, 59 cases each)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from drift.scoring.golden import V2_KEYS, check_cases, load_golden
from drift.scoring.metric_cache import from_golden
from drift.scoring.reference.pdm_score import score_v2
from tests.conftest import in_process  # drift-eval golden's main in this process

GOLDEN = Path(__file__).parent / "data" / "golden"


@pytest.fixture(scope="module")
def v1() -> dict:
    return load_golden(GOLDEN / "golden_v1.json")


@pytest.fixture(scope="module")
def v2() -> dict:
    return load_golden(GOLDEN / "golden_v2.json")


def test_v1_pdms_matches_official_on_every_case(v1: dict) -> None:
    checks = check_cases(v1, "pdms")
    assert len(checks) == 59
    bad = {f"{c.scene}/{c.case}": c.mismatches() for c in checks if c.mismatches()}
    assert not bad


def test_v2_epdms_matches_official_on_every_case(v2: dict) -> None:
    checks = check_cases(v2, "epdms")
    assert len(checks) == 59
    bad = {f"{c.scene}/{c.case}": c.mismatches() for c in checks if c.mismatches()}
    assert not bad


def test_v2_without_human_filter_matches_official(v2: dict) -> None:
    for scene in v2["scenes"]:
        cache = from_golden(scene, "v2")
        for case in scene["cases"]:
            expected = case["without_human_penalty_filter"]
            result = score_v2(cache, case["trajectory_local"], human_filter=False)
            for key in V2_KEYS:
                if key in expected and key in result.metrics:
                    assert math.isclose(result.metrics[key], expected[key], abs_tol=1e-6), (
                        scene["name"],
                        case["name"],
                        key,
                    )


def test_v1_details_collision_and_ttc_indices(v1: dict) -> None:
    from drift.scoring.reference.pdm_score import score_v1

    for scene in v1["scenes"]:
        cache = from_golden(scene, "v1")
        for case in scene["cases"]:
            result = score_v1(cache, case["trajectory_local"])
            details = case["details"]["pred"]
            assert math.isclose(result.raw_progress_m, details["raw_progress_m"], abs_tol=1e-6)
            assert result.collision_time_idx == (
                -1 if details["collision_time_idx"] is None else details["collision_time_idx"]
            )
            assert result.ttc_time_idx == (
                -1 if details["ttc_time_idx"] is None else details["ttc_time_idx"]
            )


@pytest.mark.parametrize("name", ["golden_v1.json", "golden_v2.json"])
def test_drift_eval_golden_command(name: str) -> None:
    result = in_process("drift.cli.eval", "golden", "--cases", str(GOLDEN / name))
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr
    assert "59/59 cases agree" in result.stdout


def test_drift_eval_golden_exits_nonzero_on_a_mismatch(tmp_path: Path, v1: dict) -> None:
    doctored = json.loads(json.dumps(v1))
    doctored["scenes"][0]["cases"][0]["official"]["ego_progress"] += 0.01
    path = tmp_path / "doctored.json"
    path.write_text(json.dumps(doctored))
    result = in_process("drift.cli.eval", "golden", "--cases", str(path))
    assert result.returncode == 1
    assert "FAIL straight_free" in result.stdout and "ego_progress" in result.stdout


def test_drift_eval_golden_bad_file_exit_2(tmp_path: Path) -> None:
    path = tmp_path / "x.json"
    path.write_text("{not json")
    result = in_process("drift.cli.eval", "golden", "--cases", str(path))
    assert (
        result.returncode == 2 and result.stderr.startswith("error: ") and "x.json" in result.stderr
    )


@pytest.mark.parametrize("pdm_from", ["official", "ours"])
@pytest.mark.parametrize("version", ["v1", "v2"])
def test_scene_format_path_matches_official(
    version: str, pdm_from: str, v1: dict, v2: dict
) -> None:
    """Each golden scene converted into the project's scene format and map model, its metric
    cache computed by our code (10 Hz interpolation, drivable map, with PDM-Closed from the
    official cache or from our own PDM-Closed), reproduces every official sub-score."""
    from drift.scoring.golden import V1_KEYS, golden_map_layers, golden_scene
    from drift.scoring.metric_cache import from_scene
    from drift.scoring.reference.pdm_score import epdms, score_v1

    data = v1 if version == "v1" else v2
    for scene in data["scenes"]:
        layers = golden_map_layers(scene)
        cache = from_scene(golden_scene(scene, version, pdm_from=pdm_from), layers, version)
        if version == "v2":
            prev = from_scene(
                golden_scene(scene, version, prev=True, pdm_from=pdm_from), layers, version
            )
        for case in scene["cases"]:
            if version == "v1":
                result = score_v1(cache, case["trajectory_local"])
                ours, keys = dict(result.metrics, score=result.score), V1_KEYS
            else:
                result = score_v2(cache, case["trajectory_local"])
                ec, final = epdms(result, score_v2(prev, case["trajectory_local_prev"]))
                ours = dict(
                    result.metrics,
                    pdm_score=result.score,
                    two_frame_extended_comfort=ec,
                    score=final,
                )
                keys = V2_KEYS
            for key in keys:
                if key in case["official"]:
                    assert math.isclose(ours[key], case["official"][key], abs_tol=1e-6), (
                        scene["name"],
                        case["name"],
                        key,
                    )
