"""Building a cache's prior (``build_prior``) and reusing a stored one (``ensure_prior``): the
scenes and the pool read shard by shard, the selection (``drift.data.prior.selection``) run in
worker processes over chunks of scenes on one map, the result written atomically to
``drift.data.prior.file.prior_path``.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from drift.data.atomic import atomic_write_with
from drift.data.cache import SceneCache
from drift.data.prior.file import prior_path, stored_meta
from drift.data.prior.selection import (
    PriorParams,
    candidate_indices,
    drivable_area,
    forget_areas,
    scene_rng,
    select_prior,
)
from drift.data.scene import NUM_TRAJECTORY_POSES
from drift.errors import DriftError
from drift.executors.parallel import parallel_map

CHUNK_SCENES = 256  # scenes per worker task: large enough to amortise the task overhead
ESTIMATE_SCENES = 100_000  # the summary line extrapolates the build time to this many scenes
BENCHMARK_SCENES = 16  # scenes timed at the candidate cap when the pool is smaller than the cap

_POOL: dict[str, np.ndarray] = {}


def _init_worker(pool_xy: np.ndarray) -> None:
    _POOL["xy"] = pool_xy


def _select_chunk(
    scenes_dir: str,
    map_name: str,
    map_sha256: str,
    tokens: list[str],
    poses: np.ndarray,
    excluded: list[np.ndarray],
    params: PriorParams,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Worker: rows (n, K), count (n,), admissible (n,), candidates (n,) of scenes on one map."""
    pool_xy = _POOL["xy"]
    area = drivable_area(scenes_dir, map_name, map_sha256)
    out = np.full((len(tokens), params.num_trajectories), -1, dtype=np.int32)
    count, admissible, tested = (np.zeros(len(tokens), dtype=np.int32) for _ in range(3))
    for i, token in enumerate(tokens):
        rng = scene_rng(params.seed, token)
        cands = candidate_indices(rng, len(pool_xy), excluded[i], params.max_candidates)
        out[i], count[i], admissible[i] = select_prior(pool_xy, cands, poses[i], area, params, rng)
        tested[i] = len(cands)
    return out, count, admissible, tested


def _read_scenes(cache: SceneCache) -> dict[str, Any]:
    """Tokens, links, maps, poses (N, 3) and expert positions (N, 8, 2) of every scene."""
    tokens, predecessors, maps, poses, experts = [], [], [], [], []
    for _, scenes in cache.iter_shards():  # one shard's records held at a time
        for scene in scenes:
            tokens.append(scene.token)
            predecessors.append(scene.predecessor_token)
            maps.append(scene.map_name)
            poses.append(scene.ego_pose)
            experts.append(scene.human_trajectory()[:, :2])
    return {
        "tokens": tokens,
        "predecessors": predecessors,
        "maps": maps,
        "poses": np.asarray(poses, dtype=np.float64).reshape(-1, 3),
        "experts": np.asarray(experts, dtype=np.float32).reshape(-1, NUM_TRAJECTORY_POSES, 2),
    }


def ego_runs(tokens: list[str], predecessors: list[str]) -> dict[str, str]:
    """Token → one representative token of its ego run (scenes chained by predecessor links)."""
    parent: dict[str, str] = {}

    def root(token: str) -> str:
        parent.setdefault(token, token)
        while parent[token] != token:
            parent[token] = parent[parent[token]]  # path halving
            token = parent[token]
        return token

    for token, predecessor in zip(tokens, predecessors, strict=True):
        parent[root(token)] = root(predecessor or token)
    return {token: root(token) for token in tokens}


def _seconds_at_cap(
    cache: SceneCache, scenes: dict[str, Any], pool_xy: np.ndarray, params: PriorParams
) -> float:
    """Seconds per scene of :func:`select_prior` with ``max_candidates`` candidates (drawn with
    replacement from the pool), on up to ``BENCHMARK_SCENES`` scenes, one process."""
    if not len(pool_xy):
        return 0.0
    rows = np.linspace(0, len(scenes["tokens"]) - 1, BENCHMARK_SCENES).astype(int)
    root = str(Path(cache.root).resolve())  # the key _select_all's chunks built the areas under
    areas = {m: drivable_area(root, m, cache.manifest["maps"].get(m, {}).get("sha256", ""))
             for m in {scenes["maps"][i] for i in rows}}  # fmt: skip
    rng = np.random.default_rng(params.seed)
    start = time.perf_counter()
    for i in rows:
        candidates = rng.integers(len(pool_xy), size=params.max_candidates)
        area = areas[scenes["maps"][i]]
        select_prior(pool_xy, candidates, scenes["poses"][i], area, params, rng)
    return (time.perf_counter() - start) / len(rows)


def _same_dir(a: str | Path, b: str | Path) -> bool:
    return Path(a).resolve() == Path(b).resolve()


def _exclusions(scenes: dict[str, Any], pool: dict[str, Any]) -> list[np.ndarray]:
    """Per scene, the pool rows of its own ego run (itself, predecessor, successor, …)."""
    runs = ego_runs(
        scenes["tokens"] + pool["tokens"], scenes["predecessors"] + pool["predecessors"]
    )
    rows: dict[str, list[int]] = {}
    for row, token in enumerate(pool["tokens"]):
        rows.setdefault(runs[token], []).append(row)
    return [np.asarray(rows.get(runs[t], []), dtype=np.int64) for t in scenes["tokens"]]


def _select_all(
    cache: SceneCache,
    scenes: dict[str, Any],
    excluded: list[np.ndarray],
    pool_xy: np.ndarray,
    params: PriorParams,
    workers: int,
    progress: bool,
) -> tuple[np.ndarray, ...]:
    """Rows (N, K), count (N,), admissible (N,), candidates (N,) of every scene, by map chunks."""
    tasks = []
    root = str(Path(cache.root).resolve())  # a Ray or SLURM worker elsewhere: absolute
    for name in sorted(set(scenes["maps"])):
        rows = [i for i, m in enumerate(scenes["maps"]) if m == name]
        sha = cache.manifest["maps"].get(name, {}).get("sha256", "")
        for lo in range(0, len(rows), CHUNK_SCENES):
            chunk = rows[lo : lo + CHUNK_SCENES]
            tasks.append((chunk, (root, name, sha, [scenes["tokens"][i] for i in chunk],
                          scenes["poses"][chunk], [excluded[i] for i in chunk], params)))  # fmt: skip
    n = len(scenes["tokens"])
    out = (np.full((n, params.num_trajectories), -1, dtype=np.int32),
           *(np.zeros(n, dtype=np.int32) for _ in range(3)))  # fmt: skip
    with tqdm(total=n, desc="prior", unit="scene", disable=not progress) as bar:

        def collect(chunk: list[int], result: tuple[np.ndarray, ...]) -> None:
            for array, values in zip(out, result, strict=True):
                array[chunk] = values
            bar.update(len(chunk))

        # on the active executor (drift/executors/parallel.py): in this process (local, one
        # worker or one chunk), in a spawn pool (the trainer calls this with torch loaded, and
        # forking its threads can hang) stopped with this process on Ctrl-C / SIGTERM
        # (drift/data/workers.py), as Ray tasks or a SLURM job array; chunks land by row
        calls = [args for _, args in tasks]
        try:
            for i, result in parallel_map(
                _select_chunk, calls, workers, _init_worker, (pool_xy,), name="drift-prior"
            ):
                collect(tasks[i][0], result)
        finally:
            _POOL.clear()  # the inline path's pool (a worker's goes with its process)
    return out


def build_prior(
    scenes_dir: str | Path,
    pool_dir: str | Path | None = None,
    params: PriorParams | None = None,
    workers: int = 1,
    progress: bool = True,
) -> Path:
    """Compute the prior of ``scenes_dir`` (at :func:`prior_path`, atomically) from the experts
    of ``pool_dir``.

    pool_dir: the cache whose experts are candidates; default ``scenes_dir`` itself (a train
    split). Val / test caches should pass the train cache. workers: processes; scenes are
    grouped by map so each worker builds a network's drivable area once.
    """
    params = params or PriorParams()
    if workers < 1:
        raise DriftError(f"prior: --workers {workers} must be ≥ 1")
    start = time.perf_counter()
    cache = SceneCache(scenes_dir)
    pool_dir = scenes_dir if pool_dir is None else pool_dir
    pool_cache = cache if _same_dir(pool_dir, scenes_dir) else SceneCache(pool_dir)
    scenes = _read_scenes(cache)
    pool = scenes if pool_cache is cache else _read_scenes(pool_cache)
    read_s = time.perf_counter() - start
    select_start = time.perf_counter()
    source_index, count, admissible, tested = _select_all(
        cache, scenes, _exclusions(scenes, pool), pool["experts"], params, workers, progress
    )
    select_s = time.perf_counter() - select_start
    n, k = len(scenes["tokens"]), params.num_trajectories
    trajectories = np.zeros((n, k, NUM_TRAJECTORY_POSES, 2), dtype=np.float32)
    has = source_index >= 0
    trajectories[has] = pool["experts"][source_index[has]]
    seconds = time.perf_counter() - start

    mean_tested = float(tested.mean()) if n else 0.0
    if mean_tested >= params.max_candidates or not n:
        per_scene_select = select_s / max(n, 1)  # measured at the cap already
    else:  # a small pool: time a few scenes at the cap so the 100k estimate is not optimistic
        per_scene_select = _seconds_at_cap(cache, scenes, pool["experts"], params) / workers
    read = n + (len(pool["tokens"]) if pool_cache is not cache else 0)
    stats = {
        "scenes": n,
        "pool_scenes": len(pool["tokens"]),
        "mean_candidates": mean_tested,
        "mean_admissible": float(admissible.mean()) if n else 0.0,
        "short": int((count < k).sum()),  # scenes with fewer than 32 distinct trajectories
        "empty": int((count == 0).sum()),
        "seconds": seconds,
        "scenes_per_s": n / seconds if seconds > 0 else 0.0,
        "estimate_100k_s": ESTIMATE_SCENES * (read_s / max(read, 1) + per_scene_select),
        "workers": workers,
    }
    forget_areas()  # tiles of big city maps are not kept in the caller's process
    meta = {
        "scenes_hash": cache.content_hash,
        "pool_hash": pool_cache.content_hash,
        "pool_path": str(Path(pool_dir).resolve()),
        "params": asdict(params),
        "stats": stats,
        "created": time.strftime("%Y-%m-%d %H:%M:%S"),  # shows in the summary when reused
    }
    arrays = {
        "tokens": np.asarray(scenes["tokens"], dtype=str),
        "trajectories": trajectories,
        "count": count.astype(np.int16),
        "mask": np.arange(k)[None, :] < count[:, None],
        "source_index": source_index,
        "pool_tokens": np.asarray(pool["tokens"], dtype=str),
        "admissible": admissible,
        "candidates": tested,
        "meta": np.asarray(json.dumps(meta, sort_keys=True)),
    }
    path = prior_path(scenes_dir)
    atomic_write_with(path, lambda handle: np.savez(handle, **arrays))
    return path


def ensure_prior(
    scenes_dir: str | Path,
    pool_dir: str | Path | None = None,
    *,
    max_candidates: int = PriorParams.max_candidates,
    check_midpoints: bool = PriorParams.check_midpoints,
    seed: int = PriorParams.seed,
    workers: int = 1,
    progress: bool = True,
) -> Path:
    """The prior of ``scenes_dir`` (:func:`prior_path`), reused when both caches' content
    hashes and the parameters match the stored ones, else (re)computed with
    :func:`build_prior`. The trainer and ``drift-data prior`` call this."""
    params = PriorParams(max_candidates=max_candidates, check_midpoints=check_midpoints, seed=seed)
    scenes_hash = SceneCache(scenes_dir).content_hash
    pool_dir = scenes_dir if pool_dir is None else pool_dir
    pool_hash = (
        scenes_hash if _same_dir(pool_dir, scenes_dir) else SceneCache(pool_dir).content_hash
    )
    path = prior_path(scenes_dir)
    meta = stored_meta(path) if path.exists() else None
    if (
        meta is not None
        and meta.get("scenes_hash") == scenes_hash
        and meta.get("pool_hash") == pool_hash
        and meta.get("params") == asdict(params)
    ):
        return path
    return build_prior(scenes_dir, pool_dir, params, workers, progress)
