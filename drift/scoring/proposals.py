"""Proposal diagnostics (issue 16 item 1): what a planner's K proposals score and how they spread.

Every proposal of every scene is scored with the fast scorer (PDMS v1, EPDMS v2) exactly as if
it were the submitted plan, the final plan in the same scorer call, and per scene (a row of
``proposals.csv``, columns :data:`COLUMNS` then :func:`alpha_columns`):

- scores: ``final_*``, ``oracle_*`` (best of K: the ceiling of any selector), ``mean_*``,
  ``median_*``, ``random_*`` (proposal ``random_proposal``, drawn per scene by
  :func:`random_index`), ``final_beats_all_*`` (final > every proposal), for pdms and epdms;
- diversity: ``pairwise_ade`` (mean ADE over the K(K−1)/2 pairs, m), ``spread`` (mean
  distance of the K endpoints to their centroid, m), the same per α group
  (``pairwise_ade_a0.5``, ``spread_a0.5``; NaN where a scene has fewer than 2 of the group);
- ``min_ade`` / ``min_fde`` to the expert, ``prior_coverage`` (share of the scene's prior set
  within :data:`COVERAGE_ADE_M` ADE of some proposal; NaN with ``prior=False`` or an empty set),
  ``collapsed`` (spread < :data:`COLLAPSE_SPREAD_M`);
- ``final_in_hull`` (share of the final plan's 8 waypoints inside the convex hull of the K
  proposals' waypoints of the same step), ``final_to_nearest`` (ADE to its nearest proposal, m).

Proposals carry positions only; their headings are the ``mean`` aggregator's
(components/aggregators/mean.py ``path_headings``), twinned in numpy by :func:`path_headings`.
EPDMS's two-frame comfort of proposal k reads the predecessor scene's proposal k (what scoring
a predictions file of proposal k alone gives); a predecessor that is not predicted: NaN, its
weight dropped (navsim.md §4.5), as drift/scoring/evaluate.py does.
"""

from __future__ import annotations

import csv
import io
import math
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from tqdm import tqdm

from drift.data.atomic import atomic_write_bytes, atomic_write_json, remove_stale_temps
from drift.data.cache import SceneCache
from drift.data.predictions import load_predictions
from drift.data.workers import check_workers
from drift.errors import DriftError
from drift.executors.parallel import parallel_map
from drift.scoring.evaluate import bootstrap_ci, chunk_size

STANDSTILL_M = 0.05  # components/aggregators/mean.py STANDSTILL_M: shorter steps keep the heading
COLLAPSE_SPREAD_M = 0.5  # endpoints within half a metre of their centroid: one plan, K copies
# (well under a lane width of ~3.5 m and under the 1 m coverage radius: proposals this close
# cannot cover distinct manoeuvres)
COVERAGE_ADE_M = 1.0  # issue 16: a prior trajectory is covered within 1 m ADE of a proposal
HULL_TOLERANCE_M = 1e-4  # inside a hull within 0.1 mm: float32 positions (ulp ~4e-6 m at 50 m)
# land off the segment of a degenerate (collinear) hull by rounding alone
RANDOM_SEED = 0  # random_index: proposal drawn by default_rng([RANDOM_SEED, crc32(token)])
FILES = ("proposals.csv", "proposals_summary.json")  # written by write_diagnostics
METRICS = ("pdms", "epdms")
SCORE_STATS = ("final", "oracle", "mean", "median", "random", "final_beats_all")
COLUMNS = (
    "token",
    *(f"{stat}_{metric}" for metric in METRICS for stat in SCORE_STATS),
    "random_proposal",
    "pairwise_ade",
    "spread",
    "min_ade",
    "min_fde",
    "prior_coverage",
    "collapsed",
    "final_in_hull",
    "final_to_nearest",
)  # then alpha_columns(groups), in ascending α


def path_headings(positions: np.ndarray) -> np.ndarray:
    """(..., T, 2) → (..., T) heading of each waypoint from the step that reaches it (the first
    from the origin); a step of at most STANDSTILL_M keeps the previous heading (0 at first).
    The numpy twin of components/aggregators/mean.py path_headings."""
    positions = np.asarray(positions)
    previous = np.concatenate([np.zeros_like(positions[..., :1, :]), positions[..., :-1, :]], -2)
    step = positions - previous
    heading = np.arctan2(step[..., 1], step[..., 0])
    moving = np.linalg.norm(step, axis=-1) > STANDSTILL_M
    out = np.empty_like(heading)
    last = np.zeros_like(heading[..., 0])
    for t in range(positions.shape[-2]):
        last = np.where(moving[..., t], heading[..., t], last)
        out[..., t] = last
    return out


def proposal_poses(proposals: np.ndarray) -> np.ndarray:
    """(N, K, 8, 2) positions → (N, K, 8, 3) float32 poses, headings by :func:`path_headings`:
    what a predictions file holding proposal k as its poses would hold."""
    proposals = np.asarray(proposals, dtype=np.float32)
    return np.concatenate([proposals, path_headings(proposals)[..., None]], -1).astype(np.float32)


def random_index(token: str, count: int) -> int:
    """The proposal of ``random_*``: drawn from ``default_rng([RANDOM_SEED, crc32(token)])``,
    the same for a scene whatever else the file holds."""
    return int(np.random.default_rng([RANDOM_SEED, zlib.crc32(token.encode())]).integers(count))


def alpha_groups(alpha: np.ndarray | None) -> list[float]:
    """The distinct α values of ``proposal_alpha`` (K,) or (N, K), ascending; [] without."""
    return [] if alpha is None else [float(a) for a in np.unique(np.asarray(alpha))]


def alpha_columns(groups: list[float]) -> tuple[str, ...]:
    names = tuple(f"{kind}_a{a:g}" for a in groups for kind in ("pairwise_ade", "spread"))
    if len(set(names)) != len(names):
        raise DriftError(f"proposal_alpha: groups {groups} share a column name; α differ < 1e-6")
    return names


def _ade(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean waypoint distance of (..., T, 2) against (..., T, 2), broadcast."""
    return np.linalg.norm(a - b, axis=-1).mean(axis=-1)


def _diversity(points: np.ndarray) -> tuple[float, float]:
    """(k, T, 2) → (mean pairwise ADE, endpoint spread); NaN, NaN for fewer than 2 (groups)
    except spread 0 for a single proposal of the whole set (K = 1 has no spread)."""
    k = len(points)
    if k < 2:
        return math.nan, (0.0 if k == 1 else math.nan)
    pairs = _ade(points[:, None], points[None])[np.triu_indices(k, 1)]
    ends = points[:, -1]
    return float(pairs.mean()), float(np.linalg.norm(ends - ends.mean(0), axis=-1).mean())


def _in_hull(final: np.ndarray, proposals: np.ndarray) -> np.ndarray:
    """(N, T, 2) final positions, (N, K, T, 2) → (N,) share of steps inside the hull of the K
    waypoints of that step (boundary and degenerate hulls: within HULL_TOLERANCE_M)."""
    n, k, t, _ = proposals.shape
    clouds = shapely.multipoints(np.swapaxes(proposals, 1, 2).reshape(n * t, k, 2))
    hulls = shapely.convex_hull(clouds)
    points = shapely.points(final.reshape(n * t, 2))
    inside = shapely.distance(hulls, points) <= HULL_TOLERANCE_M
    return inside.reshape(n, t).mean(axis=1)


def diagnose(
    tokens: list[str],
    final_poses: np.ndarray,
    proposals: np.ndarray,
    scores: dict[str, np.ndarray],
    expert: np.ndarray,
    alpha: np.ndarray | None = None,
    prior: tuple[np.ndarray, np.ndarray] | None = None,
) -> list[dict[str, Any]]:
    """Per-scene rows (:data:`COLUMNS` + :func:`alpha_columns`) from arrays, no cache needed.

    tokens (N,); final_poses (N, 8, 3) and proposals (N, K, 8, 2) local rear-axle; scores
    ``{"pdms": (N, K), "epdms": (N, K), "final_pdms": (N,), "final_epdms": (N,)}``; expert
    (N, 8, ≥2); alpha (K,) or (N, K) or None; prior (trajectories (N, P, 8, 2), count (N,)) or
    None (prior_coverage NaN)."""
    proposals = np.asarray(proposals, dtype=np.float64)
    final = np.asarray(final_poses, dtype=np.float64)[..., :2]
    expert = np.asarray(expert, dtype=np.float64)[..., :2]
    n, k = proposals.shape[:2]
    groups = alpha_groups(alpha)
    if alpha is not None:
        alpha = np.broadcast_to(np.asarray(alpha), (n, k))
    in_hull = _in_hull(final, proposals) if n else np.zeros(0)
    rows = []
    for i, token in enumerate(tokens):
        row: dict[str, Any] = {"token": token}
        pick = random_index(token, k)
        for metric in METRICS:
            each = np.asarray(scores[metric][i], dtype=np.float64)
            own = float(scores[f"final_{metric}"][i])
            row[f"final_{metric}"] = own
            row[f"oracle_{metric}"] = float(each.max())
            row[f"mean_{metric}"] = float(each.mean())
            row[f"median_{metric}"] = float(np.median(each))
            row[f"random_{metric}"] = float(each[pick])
            row[f"final_beats_all_{metric}"] = bool(own > each.max())
        row["random_proposal"] = pick
        row["pairwise_ade"], row["spread"] = _diversity(proposals[i])
        to_expert = np.linalg.norm(proposals[i] - expert[i], axis=-1)  # (K, 8)
        row["min_ade"] = float(to_expert.mean(axis=1).min())
        row["min_fde"] = float(to_expert[:, -1].min())
        row["prior_coverage"] = math.nan
        if prior is not None and int(prior[1][i]) > 0:
            sets = np.asarray(prior[0][i][: int(prior[1][i])], dtype=np.float64)  # (c, 8, 2)
            nearest = _ade(sets[:, None], proposals[i][None]).min(axis=1)
            row["prior_coverage"] = float((nearest <= COVERAGE_ADE_M).mean())
        row["collapsed"] = bool(row["spread"] < COLLAPSE_SPREAD_M)
        row["final_in_hull"] = float(in_hull[i])
        row["final_to_nearest"] = float(_ade(proposals[i], final[i]).min())
        for a in groups:
            members = proposals[i][alpha[i] == a]
            row[f"pairwise_ade_a{a:g}"], row[f"spread_a{a:g}"] = _diversity(members)
            if len(members) == 1:
                row[f"spread_a{a:g}"] = math.nan  # one proposal of a group: no spread
        rows.append(row)
    return rows


def _score_job(cache_dir: str, tokens: list[str], plans: np.ndarray) -> dict[str, Any]:
    """Worker: plans (n, 1 + K, 8, 3) of n scenes (final first) in one score_versions call,
    the metric caches made once per scene and shared by its 1 + K plans."""
    from drift.scoring.fast import score_versions
    from drift.scoring.metric_cache import from_scene

    cache = SceneCache(cache_dir)
    scenes = [cache.scene(t) for t in tokens]
    per_scene = plans.shape[1]
    requests = {}
    for version in ("v1", "v2"):
        caches = [from_scene(s, cache.map(s.map_name), version) for s in scenes]
        requests[version] = (
            [c for c in caches for _ in range(per_scene)],
            plans.reshape(-1, 8, 3).astype(np.float64),
        )
    results = score_versions(requests)
    return {
        "pdms": np.array([r.score for r in results["v1"]]).reshape(len(scenes), per_scene),
        "v2": results["v2"],
        "expert": np.stack([s.human_trajectory()[:, :2] for s in scenes]) if scenes else None,
        "predecessor": [s.predecessor_token for s in scenes],
    }


def score_plans(
    scenes_dir: str | Path,
    tokens: list[str],
    poses: np.ndarray,
    proposals: np.ndarray,
    workers: int = 1,
    progress: bool = True,
) -> dict[str, np.ndarray]:
    """Score the final plans poses (N, 8, 3) and every proposal (N, K, 8, 2) of the scenes
    ``tokens`` (in cache order): one score_versions call per job of at most JOB_SCENES scenes
    (drift/scoring/evaluate.py's chunk_size) on the active executor (``workers`` processes
    locally). → {"pdms": (N, K), "epdms": (N, K), "final_pdms": (N,), "final_epdms": (N,),
    "expert": (N, 8, 2)}."""
    from drift.scoring.fast import epdms_batch

    check_workers(workers)
    n, k = proposals.shape[:2]
    plans = np.concatenate([np.asarray(poses, np.float32)[:, None], proposal_poses(proposals)], 1)
    size = chunk_size(n, workers)
    starts = list(range(0, n, size))
    root = str(Path(scenes_dir).resolve())  # a Ray or SLURM worker elsewhere: absolute
    calls = [(root, tokens[s : s + size], plans[s : s + size]) for s in starts]
    parts: list[dict[str, Any]] = [{}] * len(starts)  # in job order: rows are scene-major
    bar = tqdm(total=n, desc=f"score 1 + {k} plans", unit="scene", disable=not progress)
    # in this process, a spawn pool that stops on Ctrl-C / SIGTERM, Ray tasks or a SLURM job
    # array (drift/executors/parallel.py)
    for i, part in parallel_map(_score_job, calls, workers, name="drift-proposals"):
        parts[i] = part
        bar.update(len(part["predecessor"]))
    bar.close()
    pdms = np.concatenate([p["pdms"] for p in parts]) if parts else np.zeros((0, k + 1))
    v2 = [r for p in parts for r in p["v2"]]  # (N · (1 + K)) Results, scene-major
    row = {t: i for i, t in enumerate(tokens)}
    before = [row.get(t) if t else None for p in parts for t in p["predecessor"]]
    previous = [None if j is None else v2[j * (k + 1) + c] for j in before for c in range(k + 1)]
    epdms = np.array([score for _, score in epdms_batch(v2, previous)]).reshape(n, k + 1)
    expert = np.concatenate([p["expert"] for p in parts]) if parts else np.zeros((0, 8, 2))
    return {"pdms": pdms[:, 1:], "epdms": epdms[:, 1:], "final_pdms": pdms[:, 0],
            "final_epdms": epdms[:, 0], "expert": expert}  # fmt: skip


def load_proposal_predictions(path: str | Path) -> dict[str, np.ndarray]:
    """The predictions file (drift/data/predictions.py), refused in one line without proposals."""
    if Path(path).suffix == ".pkl":
        raise DriftError(f"{path}: a NAVSIM submission holds no proposal set; pass a .npz")
    arrays = load_predictions(path)
    if "proposals" not in arrays:
        raise DriftError(
            f"{path}: no proposals array: the planner has no proposal set (e.g. "
            "constant_velocity, ego_mlp, generator none); diagnose a planner that proposes"
        )
    return arrays


def summarize(rows: list[dict[str, Any]], columns: tuple[str, ...]) -> dict[str, Any]:
    """Per column the mean over scenes (NaN rows left out) and its 95% percentile bootstrap
    interval (drift/scoring/evaluate.py bootstrap_ci, seeded), plus the aggregation gaps."""

    def stat(values: np.ndarray) -> dict[str, Any]:
        values = values[np.isfinite(values)]
        low, high = bootstrap_ci(values)
        mean = float(values.mean()) if len(values) else math.nan
        return {"mean": mean, "ci95": [low, high], "scenes": len(values)}

    table = {c: np.array([r[c] for r in rows], dtype=float) for c in columns if c != "token"}
    out: dict[str, Any] = {"columns": {c: stat(v) for c, v in table.items()}}
    out["aggregation_gap"] = {
        m: stat(table[f"oracle_{m}"] - table[f"final_{m}"]) for m in METRICS
    }  # oracle − final, per scene then averaged
    out["final_beats_all_share"] = {
        m: out["columns"][f"final_beats_all_{m}"]["mean"] for m in METRICS
    }
    out["collapse_share"] = out["columns"]["collapsed"]["mean"]
    return out


def write_diagnostics(out_dir: str | Path, rows: list[dict], columns: tuple[str, ...],
                      summary: dict[str, Any]) -> None:  # fmt: skip
    """proposals.csv then proposals_summary.json (removed first, written last), atomically."""
    out_dir = Path(out_dir)
    remove_stale_temps(out_dir)
    (out_dir / FILES[1]).unlink(missing_ok=True)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([row[c] for c in columns])
    atomic_write_bytes(out_dir / FILES[0], buffer.getvalue().encode())
    atomic_write_json(out_dir / FILES[1], summary)


def proposal_diagnostics(
    scenes_dir: str | Path,
    predictions_path: str | Path,
    out_dir: str | Path,
    prior: bool = True,
    workers: int = 1,
    progress: bool = True,
) -> dict[str, Any]:
    """Diagnose the proposals of ``predictions_path`` on ``scenes_dir``: writes
    ``out_dir/proposals.csv`` (one row per predicted scene, cache order) and
    ``out_dir/proposals_summary.json``; returns the summary. ``prior``: the coverage of the
    scene cache's prior set (drift/data/prior, computed once and kept in the derived cache)."""
    arrays = load_proposal_predictions(predictions_path)
    cache = SceneCache(scenes_dir)
    given = {str(t): i for i, t in enumerate(arrays["tokens"])}
    unknown = [t for t in given if t not in cache]
    if unknown:
        raise DriftError(
            f"{len(unknown)} predicted tokens are not in {scenes_dir} (first {unknown[0]}); "
            "diagnose them on the cache they came from"
        )
    tokens = [t for t in cache.tokens if t in given]
    order = np.array([given[t] for t in tokens], dtype=np.int64)
    poses, proposals = arrays["poses"][order], arrays["proposals"][order]
    alpha = arrays.get("proposal_alpha")
    if alpha is not None and alpha.ndim == 2:
        alpha = alpha[order]
    scores = score_plans(scenes_dir, tokens, poses, proposals, workers, progress)
    prior_sets = None
    if prior:
        from drift.data.prior.build import ensure_prior
        from drift.data.prior.file import load_prior

        ensure_prior(scenes_dir, workers=workers, progress=progress)
        stored = load_prior(scenes_dir)
        sets = [stored.get(t) for t in tokens]
        prior_sets = (np.stack([s for s, _ in sets]), np.array([c for _, c in sets]))
    rows = diagnose(tokens, poses, proposals, scores, scores["expert"], alpha, prior_sets)
    groups = alpha_groups(alpha)
    columns = (*COLUMNS, *alpha_columns(groups))
    summary = {
        "scenes_dir": str(scenes_dir),
        "split": cache.split,
        "content_hash": cache.content_hash,
        "predictions": str(predictions_path),
        "scenes": len(rows),
        "proposals": int(proposals.shape[1]),
        "alpha_groups": groups,
        "prior": prior,
        "metric_versions": {"pdms": "v1.1", "epdms": "v2.2 one-stage"},
        "thresholds": {
            "collapse_spread_m": COLLAPSE_SPREAD_M,
            "coverage_ade_m": COVERAGE_ADE_M,
            "hull_tolerance_m": HULL_TOLERANCE_M,
            "standstill_m": STANDSTILL_M,
        },
        "random_proposal": f"default_rng([{RANDOM_SEED}, crc32(token)]).integers(K) per scene",
        **summarize(rows, columns),
    }
    write_diagnostics(out_dir, rows, columns, summary)
    return summary


def proposal_line(summary: dict[str, Any]) -> str:
    """One console line of a summary: oracle / final / mean PDMS and EPDMS, gap, collapse."""
    c = summary["columns"]
    parts = [
        f"{m.upper()} oracle {c[f'oracle_{m}']['mean']:.4f} final {c[f'final_{m}']['mean']:.4f} "
        f"mean {c[f'mean_{m}']['mean']:.4f} (gap {summary['aggregation_gap'][m]['mean']:.4f})"
        for m in METRICS
    ]
    return (
        f"proposals: {summary['proposals']} on {summary['scenes']} scenes; {'; '.join(parts)}; "
        f"spread {c['spread']['mean']:.2f} m, collapsed {summary['collapse_share']:.0%}"
    )
