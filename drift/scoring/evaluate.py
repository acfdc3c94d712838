"""Score a predictions file on a scene cache: per-scene NAVSIM columns, summary, bootstrap CI.

Outputs (ARCHITECTURE.md contracts): ``scores_pdms.csv`` and ``scores_epdms.csv`` with NAVSIM's
column names and a final average row (navsim.md §5.3), and ``summary.json``.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from drift.data.atomic import atomic_write_bytes, atomic_write_json, remove_stale_temps
from drift.data.cache import SceneCache
from drift.data.workers import check_workers
from drift.errors import DriftError
from drift.executors.parallel import active, parallel_map
from drift.scoring.keys import EPDMS_COLUMNS, PDMS_COLUMNS

BOOTSTRAP_SAMPLES = 10_000
BOOTSTRAP_SEED = 0
PATHS = (
    "fast",
    "reference",
)  # drift/scoring/fast/score.py batched, pdm_score.py one scene at a time
JOB_SCENES = 100  # at most this many scenes per job (one from_scene + score call per job)
SCORE_FILES = {"pdms": "scores_pdms.csv", "epdms": "scores_epdms.csv"}  # + summary.json


def chunk_size(scenes: int, workers: int) -> int:
    """Scenes per scoring job: at most JOB_SCENES; locally small enough that every one of
    ``workers`` processes gets a job. On Ray or SLURM the cluster, not ``workers``, bounds the
    concurrency: JOB_SCENES-sized jobs. A scene's scores do not depend on its job's other
    scenes (tests/test_executors_data.py scores one cache in jobs of several sizes)."""
    if str(active().kind) != "local":
        return JOB_SCENES
    return min(JOB_SCENES, max(1, math.ceil(scenes / max(1, workers))))  # every worker busy


def _score_tokens(
    cache_dir: str,
    items: list[tuple[str, np.ndarray]],
    metrics: tuple[str, ...],
    path: str = "fast",
) -> list[dict]:
    """Worker: score (token, poses) pairs of one cache; returns per-token rows (+ v2 states).

    ``path="fast"`` scores the chunk batched (drift/scoring/fast/score.py), ``"reference"`` one scene at a
    time (pdm_score.py); both give the same answer (tests/test_scoring_fast.py)."""
    from drift.scoring.metric_cache import from_scene

    cache = SceneCache(cache_dir)
    scenes = [cache.scene(token) for token, _ in items]
    poses = np.stack([p for _, p in items]) if items else np.zeros((0, 8, 3))
    versions = {"pdms": "v1", "epdms": "v2"}
    caches = {
        versions[m]: [from_scene(s, cache.map(s.map_name), versions[m]) for s in scenes]
        for m in metrics
    }
    if path == "fast":
        from drift.scoring.fast import score_versions

        results = score_versions({v: (c, poses) for v, c in caches.items()})
    else:
        from drift.scoring.reference.pdm_score import score_v1, score_v2

        score = {"v1": score_v1, "v2": score_v2}
        results = {
            v: [score[v](c, p) for c, p in zip(cs, poses, strict=True)] for v, cs in caches.items()
        }
    out = []
    for i, scene in enumerate(scenes):
        row: dict[str, Any] = {
            "token": scene.token,
            "predecessor": scene.predecessor_token,
            "scored_by": path,  # recorded where it ran: summary.json says which path scored
        }
        if "v1" in results:
            r = results["v1"][i]
            row["pdms"] = dict(r.metrics, score=r.score)
        if "v2" in results:
            r = results["v2"][i]
            row["epdms"] = dict(r.metrics)
            row["epdms_states"] = r.simulated
        out.append(row)
    return out


def evaluate(
    scenes_dir: str | Path,
    predictions: dict[str, np.ndarray],
    metrics: tuple[str, ...] = ("pdms", "epdms"),
    workers: int = 1,
    allow_missing: bool = False,
    progress: bool = True,
    path: str = "fast",
) -> dict[str, list[dict]]:
    """Per-scene results {"pdms": rows, "epdms": rows}, rows in cache order; ``path`` (PATHS)
    scores in this process and in every worker (jobs of :func:`chunk_size` scenes on the active
    executor); each valid row records it as ``scored_by``."""
    from drift.scoring.aggregate import epdms_score
    from drift.scoring.reference.comfort import extended_comfort

    if path not in PATHS:
        raise ValueError(f"unknown scorer path {path!r} (expected one of {', '.join(PATHS)})")
    check_workers(workers)
    cache = SceneCache(scenes_dir)
    tokens = [str(t) for t in predictions["tokens"]]
    unknown = [t for t in tokens if t not in cache]
    if unknown:
        raise DriftError(
            f"{len(unknown)} predicted tokens are not in {scenes_dir} (first {unknown[0]}); score them on the cache they came from"
        )
    missing = [t for t in cache.tokens if t not in set(tokens)]
    if missing and not allow_missing:
        raise DriftError(
            f"{len(missing)} scenes of {scenes_dir} have no prediction (first {missing[0]}); pass --allow-missing to score them as NAVSIM does (valid = False, 0)"
        )
    poses = dict(zip(tokens, predictions["poses"].astype(np.float64), strict=True))
    order = [t for t in cache.tokens if t in poses]
    size = chunk_size(len(order), workers)
    chunks = [order[i : i + size] for i in range(0, len(order), size)]
    rows: list[dict] = []
    bar = tqdm(total=len(order), desc="score", unit="scene", disable=not progress)
    # absolute: a Ray or SLURM worker on another host does not start in this directory
    root = str(Path(scenes_dir).resolve())
    calls = [(root, [(t, poses[t]) for t in chunk], metrics, path) for chunk in chunks]
    # in this process (one worker or one chunk), a spawn pool that stops on Ctrl-C / SIGTERM,
    # Ray tasks or a SLURM job array (drift/executors/parallel.py); rows are keyed by token
    for _, part in parallel_map(_score_tokens, calls, workers, name="drift-score"):
        rows.extend(part)
        bar.update(len(part))
    bar.close()
    by_token = {r["token"]: r for r in rows}
    out: dict[str, list[dict]] = {}
    if "pdms" in metrics:
        out["pdms"] = []
        for token in cache.tokens:
            if token in by_token:
                row = by_token[token]
                out["pdms"].append(
                    {"token": token, "valid": True, "scored_by": row["scored_by"], **row["pdms"]}
                )
            else:
                out["pdms"].append(
                    {"token": token, "valid": False, **{k: 0.0 for k in PDMS_COLUMNS}, "score": 0.0}
                )
    if "epdms" in metrics:
        out["epdms"] = []
        for token in cache.tokens:
            row = by_token.get(token)
            if row is None:
                out["epdms"].append(
                    {
                        "token": token,
                        "valid": False,
                        **{k: 0.0 for k in EPDMS_COLUMNS},
                        "score": 0.0,
                    }
                )
                continue
            values = dict(row["epdms"])
            previous = by_token.get(row["predecessor"]) if row["predecessor"] else None
            # navsim.md §4.5 one-stage: without a predecessor EC is NaN and its weight is dropped
            ec = (
                math.nan
                if previous is None
                else float(extended_comfort(row["epdms_states"], previous["epdms_states"]))
            )
            score = epdms_score(values, ec)
            values["two_frame_extended_comfort"] = ec
            out["epdms"].append(
                {
                    "token": token,
                    "valid": True,
                    "scored_by": row["scored_by"],
                    **{k: values[k] for k in EPDMS_COLUMNS},
                    "score": score,
                }
            )
    return out


def bootstrap_ci(
    values: np.ndarray, samples: int = BOOTSTRAP_SAMPLES, seed: int = BOOTSTRAP_SEED
) -> tuple[float, float]:
    """Percentile bootstrap 95% interval of the mean (seeded, so reruns print the same)."""
    values = np.asarray(values, dtype=float)
    if len(values) == 0:
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), size=(samples, len(values)))].mean(axis=1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def _csv_bytes(
    rows: list[dict], columns: tuple[str, ...], average_token: str, index_column: bool
) -> bytes:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    header = ["token", "valid", *columns, "score"]
    writer.writerow(([""] if index_column else []) + header)
    for i, row in enumerate(rows):
        writer.writerow(
            ([i] if index_column else [])
            + [row["token"], row["valid"]]
            + [row[c] for c in columns]
            + [row["score"]]
        )
    means = [
        float(np.nanmean([r[c] for r in rows])) if rows else math.nan for c in (*columns, "score")
    ]
    writer.writerow(
        ([len(rows)] if index_column else [])
        + [average_token, all(r["valid"] for r in rows), *means]
    )
    return buffer.getvalue().encode()


def write_scores(
    out_dir: str | Path, results: dict[str, list[dict]], meta: dict[str, Any]
) -> dict[str, Any]:
    """Write the CSVs (navsim.md §5.3 columns and average rows) and summary.json, atomically.

    summary.json is written last and removed first: a run killed between the files never
    leaves a summary beside CSVs it does not describe (an earlier run's summary included). A
    previous run's CSV that this one does not write (scores_epdms.csv, rescored with
    ``--metrics pdms``) is removed too: the directory holds one run's files, never a mix."""
    out_dir = Path(out_dir)
    remove_stale_temps(out_dir)  # the temp files of a killed earlier run
    (out_dir / "summary.json").unlink(missing_ok=True)
    for metric, name in SCORE_FILES.items():
        if metric not in results:
            (out_dir / name).unlink(missing_ok=True)
    summary: dict[str, Any] = dict(meta)
    if "pdms" in results:
        atomic_write_bytes(
            out_dir / SCORE_FILES["pdms"],
            _csv_bytes(results["pdms"], PDMS_COLUMNS, "average", True),
        )
        summary["pdms"] = _summary(results["pdms"], PDMS_COLUMNS, "v1.1")
    if "epdms" in results:
        atomic_write_bytes(
            out_dir / SCORE_FILES["epdms"],
            _csv_bytes(results["epdms"], EPDMS_COLUMNS, "average_all_frames", False),
        )
        summary["epdms"] = _summary(results["epdms"], EPDMS_COLUMNS, "v2.2 one-stage")
    atomic_write_json(out_dir / "summary.json", summary)
    return summary


def _summary(rows: list[dict], columns: tuple[str, ...], version: str) -> dict[str, Any]:
    scores = np.array([r["score"] for r in rows], dtype=float)
    low, high = bootstrap_ci(scores)
    return {
        "metric_version": version,
        "scored_by": sorted({r["scored_by"] for r in rows if "scored_by" in r}),  # PATHS used
        "scenes": len(rows),
        "valid": int(sum(r["valid"] for r in rows)),
        "score": float(scores.mean()) if len(scores) else math.nan,
        "score_ci95": [low, high],
        "submetrics": {c: float(np.nanmean([r[c] for r in rows])) for c in columns} if rows else {},
    }
