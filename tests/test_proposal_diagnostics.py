"""Proposal diagnostics (drift/scoring/proposals.py, issue 16 item 1): the per-scene rows on
hand-made arrays with known answers, the numpy heading twin against the mean aggregator's, and
one end-to-end run on a scored smoke cache whose per-proposal scores must equal scoring each
proposal alone with drift.scoring.evaluate, bit for bit (library and ``drift-eval --proposals``).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from drift.data.cache import SceneCache
from drift.data.predictions import save_predictions
from drift.errors import DriftError
from drift.scoring.baselines import constant_velocity_poses
from drift.scoring.evaluate import evaluate
from drift.scoring.proposals import (
    COLLAPSE_SPREAD_M,
    COLUMNS,
    STANDSTILL_M,
    alpha_columns,
    diagnose,
    load_proposal_predictions,
    path_headings,
    proposal_poses,
    random_index,
    score_plans,
)
from tests.conftest import in_process

T = np.arange(1, 9) * 0.5  # the 8 waypoint times, s


def straight(speed: float, lateral: float = 0.0) -> np.ndarray:
    """(8, 2) positions at ``speed`` m/s along x, offset ``lateral`` m in y."""
    return np.stack([speed * T, np.full(8, lateral)], axis=-1)


def scores_of(pdms: list[float], final: float) -> dict[str, np.ndarray]:
    return {
        "pdms": np.array([pdms]),
        "epdms": np.array([pdms]),
        "final_pdms": np.array([final]),
        "final_epdms": np.array([final]),
    }


def rows_for(proposals: np.ndarray, final: np.ndarray, **extra) -> dict:
    """One scene's row from (K, 8, 2) proposals and an (8, 2) final plan."""
    poses = np.concatenate([final, path_headings(final)[:, None]], -1)[None]
    kwargs = {"scores": scores_of([0.5] * len(proposals), 0.5), "expert": final[None]} | extra
    return diagnose(["scene"], poses, proposals[None], **kwargs)[0]


def test_heading_twin_agrees_with_the_mean_aggregator_on_random_and_standstill() -> None:
    torch = pytest.importorskip("torch")
    from components.aggregators.mean import STANDSTILL_M as TORCH_STANDSTILL
    from components.aggregators.mean import path_headings as torch_headings

    assert TORCH_STANDSTILL == STANDSTILL_M
    rng = np.random.default_rng(0)
    moving = np.cumsum(rng.normal(0, 2.0, (64, 8, 2)), axis=1).astype(np.float32)
    still = np.zeros((4, 8, 2), np.float32)
    still[1, 3:] = [5.0, 0.0]  # stands, jumps forward at step 4, stands again
    still[2] = np.cumsum(np.full((8, 2), 0.02, np.float32), axis=0)  # creeps below the rule
    still[3, :, 1] = np.cumsum([0.0, 0.0, 0.2, 0.01, 0.0, -0.3, 0.04, 0.0])  # mixed
    for positions in (moving, still):
        ours = path_headings(positions)
        theirs = torch_headings(torch.from_numpy(positions)).numpy()
        assert ours.dtype == theirs.dtype == np.float32
        np.testing.assert_allclose(ours, theirs, atol=1e-6, rtol=0)
    np.testing.assert_array_equal(path_headings(still)[0], 0.0)  # never moved: heading 0
    assert (path_headings(still)[1, 4:] == 0.0).all() and path_headings(still)[2].max() == 0.0


def test_identical_proposals_have_no_spread_and_are_flagged_collapsed() -> None:
    plan = straight(8.0)
    row = rows_for(np.repeat(plan[None], 6, axis=0), plan)
    assert row["spread"] == 0.0 and row["pairwise_ade"] == 0.0 and row["collapsed"] is True
    assert row["final_to_nearest"] == 0.0  # the final is one of them
    assert row["final_in_hull"] == 1.0  # a point hull, the final on it
    assert row["min_ade"] == row["min_fde"] == 0.0  # the expert is the plan here
    assert math.isnan(row["prior_coverage"])  # no prior given


def test_final_outside_the_hull_and_its_distance_to_the_nearest_proposal() -> None:
    proposals = np.stack([straight(8.0, -1.0), straight(8.0, 1.0), straight(10.0, 0.0)])
    outside = rows_for(proposals, straight(8.0, 3.0))
    assert outside["final_in_hull"] == 0.0
    assert outside["final_to_nearest"] == pytest.approx(2.0)  # 2 m from the y = 1 proposal
    assert outside["spread"] > COLLAPSE_SPREAD_M and outside["collapsed"] is False
    between = rows_for(proposals[:2], straight(8.0, 0.0))  # a segment hull: degenerate
    assert between["final_in_hull"] == 1.0 and between["final_to_nearest"] == pytest.approx(1.0)
    assert between["pairwise_ade"] == pytest.approx(2.0) and between["spread"] == pytest.approx(1.0)
    half = rows_for(proposals, np.where(T[:, None] < 2.1, straight(8.0, 0.0), straight(8.0, 5.0)))
    assert half["final_in_hull"] == 0.5  # the first 4 steps inside, the last 4 outside


def test_score_columns_oracle_mean_median_random_and_final_beats_all() -> None:
    proposals = np.stack([straight(6.0), straight(8.0), straight(10.0)])
    each = [0.2, 0.5, 0.9]
    row = rows_for(proposals, straight(8.0), scores=scores_of(each, 0.95))
    for m in ("pdms", "epdms"):
        assert row[f"oracle_{m}"] == 0.9 and row[f"median_{m}"] == 0.5
        assert row[f"mean_{m}"] == pytest.approx(1.6 / 3)
        assert row[f"oracle_{m}"] >= row[f"mean_{m}"] >= min(each)
        assert row[f"random_{m}"] == each[random_index("scene", 3)] == each[row["random_proposal"]]
        assert row[f"final_beats_all_{m}"] is True and row[f"final_{m}"] == 0.95
    tie = rows_for(proposals, straight(8.0), scores=scores_of(each, 0.9))
    assert tie["final_beats_all_pdms"] is False  # strictly better than every proposal
    assert random_index("scene", 48) == random_index("scene", 48)  # seeded by the token


def test_min_ade_fde_and_prior_coverage() -> None:
    proposals = np.stack([straight(6.0), straight(10.0)])
    expert = straight(7.0)
    prior = np.zeros((1, 4, 8, 2))
    prior[0, 0] = proposals[1]  # exactly a proposal: covered
    prior[0, 1] = straight(8.0, 20.0)  # far from both
    prior[0, 2:] = proposals[0]  # slots beyond count (2) repeat earlier ones: not read
    row = rows_for(proposals, straight(8.0), expert=expert[None], prior=(prior, np.array([2])))
    assert row["prior_coverage"] == 0.5
    assert row["min_ade"] == pytest.approx(np.abs(T).mean() * 1.0)  # 1 m/s off the 6 m/s one
    assert row["min_fde"] == pytest.approx(4.0)
    empty = rows_for(proposals, straight(8.0), prior=(prior, np.array([0])))
    assert math.isnan(empty["prior_coverage"])


def test_alpha_groups_get_their_own_diversity_columns() -> None:
    proposals = np.stack([straight(8.0, -1.0), straight(8.0, 1.0), straight(8.0, 0.0)])
    alpha = np.array([0.5, 0.5, 0.9], np.float32)
    row = rows_for(proposals, straight(8.0), alpha=alpha)
    assert alpha_columns([0.5, float(np.float32(0.9))]) == (
        "pairwise_ade_a0.5", "spread_a0.5", "pairwise_ade_a0.9", "spread_a0.9",
    )  # fmt: skip
    assert row["spread_a0.5"] == pytest.approx(1.0) and row["pairwise_ade_a0.5"] == 2.0
    assert math.isnan(row["spread_a0.9"]) and math.isnan(row["pairwise_ade_a0.9"])  # one member


def test_a_file_without_proposals_is_refused_in_one_line(tmp_path: Path) -> None:
    path = tmp_path / "cv.npz"
    save_predictions(path, ["a"], np.zeros((1, 8, 3), np.float32))
    with pytest.raises(DriftError, match="no proposal set") as info:
        load_proposal_predictions(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def fake_proposals(cache: SceneCache) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """Constant-velocity final plans and K = 5 perturbed copies (speed × 0.5 … 1.2, one 1.5 m
    to the left), α = 0.5 for three and 0.9 for two."""
    tokens, poses = [], []
    for scene in cache:
        tokens.append(scene.token)
        poses.append(constant_velocity_poses(float(np.linalg.norm(scene.ego_status()[:2]))))
    poses = np.stack(poses)
    scale = np.array([0.5, 0.8, 1.0, 1.2, 1.0], np.float32)[None, :, None, None]
    proposals = poses[:, None, :, :2] * scale
    proposals[:, 4, :, 1] += np.linspace(0.2, 1.5, 8, dtype=np.float32)  # drifts left
    alpha = np.array([0.5, 0.5, 0.5, 0.9, 0.9], np.float32)
    return tokens, poses, proposals.astype(np.float32), alpha


def test_proposal_scores_equal_scoring_each_proposal_alone_and_the_cli_writes_them(
    scored_cache: Path, tmp_path: Path
) -> None:
    cache = SceneCache(scored_cache)
    tokens, poses, proposals, alpha = fake_proposals(cache)
    scores = score_plans(scored_cache, tokens, poses, proposals, progress=False)
    plans = proposal_poses(proposals)
    for k in range(-1, proposals.shape[1]):  # -1: the final plan
        alone = evaluate(scored_cache, {"tokens": np.array(tokens),
                                        "poses": poses if k < 0 else plans[:, k]}, progress=False)  # fmt: skip
        for metric in ("pdms", "epdms"):
            expected = np.array([r["score"] for r in alone[metric]])
            got = scores[f"final_{metric}"] if k < 0 else scores[metric][:, k]
            np.testing.assert_array_equal(got, expected)  # bit for bit, EC's predecessors too
    assert scores["pdms"].min() < scores["pdms"].max()  # the perturbations change the score

    path = tmp_path / "preds.npz"
    save_predictions(path, tokens, poses, proposals=proposals, proposal_alpha=alpha)
    out = tmp_path / "scores"
    args = ["--scenes", str(scored_cache), "--predictions", str(path), "--out", str(out)]
    result = in_process("drift.cli.eval", *args, "--proposals", "--workers", "2", "--no-progress")
    assert result.returncode == 0, result.stderr
    assert "proposals: 5 on 12 scenes" in result.stdout
    with open(out / "proposals.csv") as handle:
        rows = list(csv.DictReader(handle))
    header = (out / "proposals.csv").read_text().splitlines()[0].split(",")
    assert tuple(header) == (*COLUMNS, *alpha_columns([0.5, float(np.float32(0.9))]))
    assert [r["token"] for r in rows] == cache.tokens
    with open(out / "scores_pdms.csv") as handle:
        final = [float(r["score"]) for r in list(csv.DictReader(handle))[:-1]]
    assert [float(r["final_pdms"]) for r in rows] == final  # one scorer, same numbers
    assert [float(r["oracle_epdms"]) for r in rows] == list(scores["epdms"].max(axis=1))
    assert all(0.0 <= float(r["prior_coverage"]) <= 1.0 for r in rows)  # the prior was read
    summary = json.loads((out / "proposals_summary.json").read_text())
    assert summary["scenes"] == 12 and summary["proposals"] == 5
    assert summary["alpha_groups"] == [0.5, float(np.float32(0.9))]
    gap = summary["aggregation_gap"]["pdms"]
    oracle, final_mean = (summary["columns"][c]["mean"] for c in ("oracle_pdms", "final_pdms"))
    assert gap["mean"] == pytest.approx(oracle - final_mean) and gap["mean"] >= 0.0
    assert gap["ci95"][0] <= gap["mean"] <= gap["ci95"][1]
    assert set(summary["final_beats_all_share"]) == {"pdms", "epdms"}
    assert 0.0 <= summary["collapse_share"] <= 1.0 and summary["thresholds"]["coverage_ade_m"] == 1

    again = in_process("drift.cli.eval", *args, "--no-progress")  # without: the old files go
    assert again.returncode == 0 and not (out / "proposals.csv").exists()
    assert not (out / "proposals_summary.json").exists()
    alone = in_process("drift.cli.eval", *args, "--no-prior", "--no-progress")
    assert alone.returncode == 2 and "--no-prior applies to --proposals only" in alone.stderr
    save_predictions(path, tokens, poses)
    refused = in_process("drift.cli.eval", *args, "--proposals", "--no-progress")
    assert refused.returncode == 2 and "no proposal set" in refused.stderr


def test_the_proposals_path_imports_no_torch() -> None:
    from tests.test_imports import loaded_after

    code = "import drift.scoring.proposals, drift.cli.eval"
    assert loaded_after(code, ("torch", "lightning", "matplotlib")) == []
