"""The unconditional prior (paper §III-C, §IV-A, Fig. 2): per scene, 32 diverse expert
trajectories of *other* scenes that stay inside *this* scene's drivable area.

The drift loss uses them as the positive set of the unconditional field V_unc (paper §III-C).
Computed once per scene cache and stored in the derived-data cache (never in the scene cache,
which may be read-only or shared: drift/data/derived.py) as :func:`prior_path`, that is
``<derived cache>/<content hash>/prior.npz``::

    tokens         (N,) str          the scenes, in cache order
    trajectories   (N, 32, 8, 2)     float32 local (x, y) at 0.5 … 4.0 s, ego rear-axle frame
    count          (N,) int16        distinct selected trajectories; < 32 means padded by repetition
    mask           (N, 32) bool      True for the first ``count`` slots (the distinct ones)
    source_index   (N, 32) int32     row of each trajectory in ``pool_tokens`` (−1 when count 0)
    pool_tokens    (P,) str          the pool scenes whose experts were candidates
    admissible     (N,) int32        candidates that passed the drivable-area test
    candidates     (N,) int32        candidates tested (the pool minus exclusions, capped)
    meta           JSON string       content hashes, pool path, parameters, summary statistics

How a scene's set is chosen:

1. Candidates are the experts (``Scene.human_trajectory()[:, :2]``) of the pool cache (the train
   split; for a train cache its own scenes), minus every scene of the same ego run (the chain of
   ``predecessor_token`` links: the predecessor's expert is this expert shifted by 0.5 s, a leak).
   Experts are ego-centric, so a candidate is used unchanged in this scene's local frame.
2. A candidate is admissible when each waypoint lies in the union of the drivable polygons of the
   scene's full network map (``MapLayers.drivable_area()``, not the 100 m patch: a 4 s expert can
   reach farther), tested with ``shapely.contains_xy`` on prepared geometries (:class:`TiledArea`,
   the union cut into 32 m tiles), vectorized over all candidates' points; no loop over points.
3. Farthest-point sampling over the admissible set, in the flattened 16-D waypoint space (metres),
   from a seeded start, picks 32. Fewer admissible: all are kept and the set is padded by
   repeating them (``count``, ``mask``). None admissible: ``count`` is 0 and the trajectories
   are zeros; the drift loss then has no unconditional positives for that scene and must fall
   back (e.g. to the conditional field alone), so it has to read ``count``.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from tqdm import tqdm

from drift.data.atomic import atomic_write_with
from drift.data.cache import SceneCache
from drift.data.derived import derived_dir
from drift.data.geometry import local_to_global
from drift.data.scene import NUM_TRAJECTORY_POSES
from drift.data.workers import worker_pool
from drift.errors import CacheError, DriftError

NUM_PRIOR_TRAJECTORIES = 32  # paper §IV-A: "32 diverse trajectories are selected" per scene
PRIOR_FILE = "prior.npz"
PRIOR_VERSION = 1  # bump when the selection rule changes: stored priors are then recomputed
CHUNK_SCENES = 256  # scenes per worker task: large enough to amortise the task overhead
ESTIMATE_SCENES = 100_000  # the summary line extrapolates the build time to this many scenes
BENCHMARK_SCENES = 16  # scenes timed at the candidate cap when the pool is smaller than the cap


@dataclass(frozen=True)
class PriorParams:
    """Choices the paper leaves open (§IV-A names only "32 diverse" and "within the drivable area").

    max_candidates: pool experts tested per scene, a seeded random subset. 4096 keeps a scene at
        about 5 ms (measured on the cpu train split, 2-core laptop-class CPU: ~9 min per 100k
        scenes in one process) and leaves ~3000 admissible candidates (≈ 78 % pass on the synth
        networks), plenty for 32 spread picks; a larger cap mostly adds rarer outliers to FPS.
    check_midpoints: also test the midpoint of each segment (ego → first waypoint, then waypoint
        to waypoint). Off by default: the road-boundary loss (paper §III-D) and the drift kernel
        both act on the 8 waypoints only, and the admissibility test should match the geometry
        the loss sees; midpoints cost ~3× the time and rejected only 0.4 % more candidates on
        the cpu train split (trajectories cutting a corner between two in-road waypoints).
    seed: candidate subsets and FPS starts derive from (seed, scene token), so the result does
        not depend on scene order or worker count.
    """

    num_trajectories: int = NUM_PRIOR_TRAJECTORIES
    max_candidates: int = 4096
    check_midpoints: bool = False
    seed: int = 0
    version: int = field(default=PRIOR_VERSION)

    def __post_init__(self) -> None:
        if self.num_trajectories < 1 or self.max_candidates < 1:
            raise DriftError(
                f"prior: num_trajectories {self.num_trajectories} and max_candidates "
                f"{self.max_candidates} must be ≥ 1"
            )


# ---- point-in-area tests -----------------------------------------------------------------------
TILE_M = 32.0  # tile side: ~30 vertices per tile on the synth networks, 2–4× faster than 64–128 m
TILE_MARGIN_M = 1.0  # tiles overlap by this, so a point on a tile's edge is never on its clip line


def _polygonal(geom: shapely.Geometry) -> shapely.Geometry | None:
    """The polygons of a clip result (which may hold stray lines / points) as one MultiPolygon."""
    parts = shapely.get_parts(geom)
    parts = shapely.get_parts(parts[np.isin(shapely.get_type_id(parts), (3, 6))])
    return shapely.multipolygons(parts) if len(parts) else None


class TiledArea:
    """A drivable area cut into prepared square tiles; :meth:`contains` = ``contains_xy``.

    One prepared polygon of a whole network makes each point test scan the edges that cross the
    point's horizontal line through the whole city (~1 µs a point on DRT, more on a NAVSIM city);
    a 32 m tile bounds that to its own edges (~0.1 µs). Tiles are cut by recursive quadrant
    clipping, O(vertices · log(extent / tile)), once per map and process.
    """

    def __init__(self, area: shapely.Geometry, tile_m: float = TILE_M) -> None:
        x0, y0, x1, y1 = area.bounds if not area.is_empty else (0.0, 0.0, 0.0, 0.0)
        self.x0, self.y0, self.tile_m = x0, y0, tile_m
        self.n = 2 ** max(0, math.ceil(math.log2(max(x1 - x0, y1 - y0, tile_m) / tile_m)))
        self.tiles: dict[int, shapely.Geometry] = {}  # i * n + j → prepared tile geometry
        self._split(_polygonal(area), 0, 0, self.n)

    def _split(self, geom: shapely.Geometry | None, i: int, j: int, span: int) -> None:
        if geom is None:
            return
        if span == 1:
            shapely.prepare(geom)
            self.tiles[i * self.n + j] = geom
            return
        half, t, m = span // 2, self.tile_m, TILE_MARGIN_M
        for a in (i, i + half):
            for b in (j, j + half):
                box = (self.x0 + a * t - m, self.y0 + b * t - m,
                       self.x0 + (a + half) * t + m, self.y0 + (b + half) * t + m)  # fmt: skip
                self._split(_polygonal(shapely.clip_by_rect(geom, *box)), a, b, half)

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(n,) bool for global points x (n,), y (n,): strictly inside the area."""
        inside = np.zeros(len(x), dtype=bool)
        i = np.floor((x - self.x0) / self.tile_m).astype(np.int64)
        j = np.floor((y - self.y0) / self.tile_m).astype(np.int64)
        points = np.flatnonzero((i >= 0) & (j >= 0) & (i < self.n) & (j < self.n))
        if not len(points):
            return inside
        i, j = i[points], j[points]
        lo_i, lo_j, width = i.min(), j.min(), j.max() - j.min() + 1
        local = (i - lo_i) * width + (j - lo_j)  # a small key range: radix-sortable as uint16
        order = np.argsort(local.astype(np.uint16) if local.max() < 2**16 else local, kind="stable")
        keys = local[order]
        starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
        for start, end in zip(starts, np.r_[starts[1:], len(keys)], strict=True):
            row, col = divmod(int(keys[start]), int(width))
            tile = self.tiles.get((lo_i + row) * self.n + lo_j + col)
            if tile is not None:  # no tile: no drivable area in that square
                rows = points[order[start:end]]
                inside[rows] = shapely.contains_xy(tile, x[rows], y[rows])
        return inside


# ---- selection (pure numpy / shapely, one scene at a time) ------------------------------------
def admissible_mask(
    candidates: np.ndarray, ego_pose: np.ndarray, area: TiledArea, midpoints: bool = False
) -> np.ndarray:
    """(K,) bool: every waypoint (and segment midpoint if asked) of each candidate is inside.

    candidates: (K, 8, 2) local (x, y); ego_pose: (3,) global rear-axle pose. The last waypoint
    is tested first, for all candidates (it rejects most off-road ones), then every other point
    of the survivors in one call.
    """
    points = np.asarray(candidates, dtype=np.float64)
    if midpoints:
        previous = np.concatenate([np.zeros_like(points[:, :1]), points[:, :-1]], axis=1)
        points = np.concatenate([points, (points + previous) / 2], axis=1)
    world = local_to_global(points, np.asarray(ego_pose, dtype=np.float64))  # (K, P, 2)
    last = NUM_TRAJECTORY_POSES - 1
    alive = np.flatnonzero(area.contains(world[:, last, 0], world[:, last, 1]))
    rest = world[alive][:, np.arange(world.shape[1]) != last].reshape(-1, 2)
    ok = area.contains(rest[:, 0], rest[:, 1]).reshape(len(alive), world.shape[1] - 1).all(1)
    mask = np.zeros(len(world), dtype=bool)
    mask[alive[ok]] = True
    return mask


def farthest_point_sampling(points: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Indices (min(k, A),) of ``k`` spread rows of ``points`` (A, D), Euclidean, seeded start.

    Each pick maximises its distance to the closest row already picked (greedy k-centre), so the
    set covers the admissible manoeuvres (lane keeping, lane changes, speeds) rather than the
    densest one. A ≤ k returns every row.
    """
    count = len(points)
    if count <= k:
        return np.arange(count)
    points = np.asarray(points, dtype=np.float64)
    norms = np.einsum("ij,ij->i", points, points)
    chosen = np.empty(k, dtype=np.int64)
    chosen[0] = rng.integers(count)
    nearest = np.full(count, np.inf)
    for i in range(1, k):
        last = points[chosen[i - 1]]
        nearest = np.minimum(nearest, norms - 2 * points @ last + last @ last)  # squared distance
        chosen[i] = int(np.argmax(nearest))
    return chosen


def scene_rng(seed: int, token: str) -> np.random.Generator:
    """The generator of one scene's candidate subset and FPS start."""
    return np.random.default_rng(
        int.from_bytes(hashlib.sha256(f"{seed}|{token}".encode()).digest()[:8], "little")
    )


def candidate_indices(
    rng: np.random.Generator, pool_size: int, excluded: np.ndarray, cap: int
) -> np.ndarray:
    """Sorted pool rows (≤ cap,): a seeded random subset of the pool without ``excluded``."""
    if pool_size - len(excluded) <= cap:
        return np.setdiff1d(np.arange(pool_size), excluded)
    draw = rng.choice(pool_size, size=min(pool_size, cap + len(excluded)), replace=False)
    return np.sort(draw[~np.isin(draw, excluded)][:cap])


def select_prior(
    pool_xy: np.ndarray,
    candidates: np.ndarray,
    ego_pose: np.ndarray,
    area: TiledArea,
    params: PriorParams,
    rng: np.random.Generator,
) -> tuple[np.ndarray, int, int]:
    """One scene's set: (pool rows (num_trajectories,) int, −1 when none; count; admissible).

    pool_xy: (P, 8, 2) local expert positions of the pool; candidates: pool rows to test.
    """
    ok = candidates[admissible_mask(pool_xy[candidates], ego_pose, area, params.check_midpoints)]
    rows = np.full(params.num_trajectories, -1, dtype=np.int32)
    if len(ok):
        flat = pool_xy[ok].reshape(len(ok), -1).astype(np.float64)  # 16-D, metres
        picked = ok[farthest_point_sampling(flat, params.num_trajectories, rng)]
        rows[:] = np.resize(picked, params.num_trajectories)  # pads by repeating the picks
    return rows, min(len(ok), params.num_trajectories), len(ok)


# ---- building a cache's prior -----------------------------------------------------------------
_AREAS: dict[tuple[str, str, str], TiledArea] = {}
_POOL: dict[str, np.ndarray] = {}


def drivable_area(scenes_dir: str, map_name: str, map_sha256: str = "") -> TiledArea:
    """The tiled drivable area of one network of a cache, built once per process and map file
    (``map_sha256`` from the manifest keys it, so a rebuilt map is never served stale)."""
    key = (scenes_dir, map_name, map_sha256)
    if key not in _AREAS:
        _AREAS[key] = TiledArea(SceneCache(scenes_dir).map(map_name).drivable_area())
    return _AREAS[key]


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
    areas = {m: drivable_area(str(cache.root), m, cache.manifest["maps"].get(m, {}).get("sha256", ""))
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
    for name in sorted(set(scenes["maps"])):
        rows = [i for i, m in enumerate(scenes["maps"]) if m == name]
        sha = cache.manifest["maps"].get(name, {}).get("sha256", "")
        for lo in range(0, len(rows), CHUNK_SCENES):
            chunk = rows[lo : lo + CHUNK_SCENES]
            tasks.append((chunk, (str(cache.root), name, sha, [scenes["tokens"][i] for i in chunk],
                          scenes["poses"][chunk], [excluded[i] for i in chunk], params)))  # fmt: skip
    n = len(scenes["tokens"])
    out = (np.full((n, params.num_trajectories), -1, dtype=np.int32),
           *(np.zeros(n, dtype=np.int32) for _ in range(3)))  # fmt: skip
    with tqdm(total=n, desc="prior", unit="scene", disable=not progress) as bar:

        def collect(chunk: list[int], result: tuple[np.ndarray, ...]) -> None:
            for array, values in zip(out, result, strict=True):
                array[chunk] = values
            bar.update(len(chunk))

        if workers == 1 or len(tasks) <= 1:
            _init_worker(pool_xy)
            try:
                for chunk, args in tasks:
                    collect(chunk, _select_chunk(*args))
            finally:
                _POOL.clear()
            return out
        # spawn (the trainer calls this with torch loaded, and forking its threads can hang),
        # stopped with this process on Ctrl-C / SIGTERM: drift/data/workers.py
        with worker_pool(min(workers, len(tasks)), _init_worker, (pool_xy,)) as ex:
            futures = [ex.submit(_select_chunk, *args) for _, args in tasks]
            for (chunk, _), future in zip(tasks, futures, strict=True):
                collect(chunk, future.result())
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
    _AREAS.clear()  # tiles of big city maps are not kept in the caller's process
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


def prior_path(scenes_dir: str | Path) -> Path:
    """Where the prior of a scene cache lives: the one place every writer and reader asks
    (``<derived cache>/<content hash>/prior.npz``, drift/data/derived.py)."""
    return derived_dir(scenes_dir) / PRIOR_FILE


def _stored_meta(path: Path) -> dict[str, Any] | None:
    try:
        with np.load(path, allow_pickle=False) as data:
            return json.loads(str(data["meta"]))
    except (OSError, ValueError, KeyError):
        return None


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
    meta = _stored_meta(path) if path.exists() else None
    if (
        meta is not None
        and meta.get("scenes_hash") == scenes_hash
        and meta.get("pool_hash") == pool_hash
        and meta.get("params") == asdict(params)
    ):
        return path
    return build_prior(scenes_dir, pool_dir, params, workers, progress)


class Prior:
    """A cache's stored prior. ``get(token)`` → (trajectories (32, 8, 2) float32 local, count)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            with np.load(self.path, allow_pickle=False) as data:
                self.tokens = data["tokens"]  # (N,) str
                self.trajectories = data["trajectories"]  # (N, 32, 8, 2) float32
                self.count = data["count"]  # (N,) int16
                self.mask = data["mask"]  # (N, 32) bool
                self.source_index = data["source_index"]  # (N, 32) int32 into pool_tokens
                self.pool_tokens = data["pool_tokens"]  # (P,) str
                self.admissible = data["admissible"]  # (N,) int32
                self.meta = json.loads(str(data["meta"]))
        except (OSError, ValueError, KeyError) as exc:
            raise CacheError(
                f"{self.path}: unreadable prior ({type(exc).__name__}); delete it and rerun "
                "`drift-data prior --scenes DIR`"
            ) from None
        self._row = {str(t): i for i, t in enumerate(self.tokens)}

    def __len__(self) -> int:
        return len(self.tokens)

    def __contains__(self, token: str) -> bool:
        return token in self._row

    def row(self, token: str) -> int:
        try:
            return self._row[token]
        except KeyError:
            raise CacheError(f"{self.path}: no prior for scene {token!r}") from None

    def get(self, token: str) -> tuple[np.ndarray, int]:
        """(trajectories (32, 8, 2) float32, count): slots ≥ count repeat earlier ones."""
        i = self.row(token)
        return self.trajectories[i], int(self.count[i])

    def summary(self) -> str:
        s, k = self.meta["stats"], self.meta["params"]["num_trajectories"]
        return (
            f"{self.path}: {s['scenes']} scenes, pool {s['pool_scenes']} ({self.meta['pool_path']}), "
            f"mean admissible {s['mean_admissible']:.1f} of {s['mean_candidates']:.1f} candidates, "
            f"{s['short']} scenes with < {k} ({s['empty']} with none), {s['seconds']:.1f} s "
            f"({s['scenes_per_s']:.0f} scenes/s with {s['workers']} worker(s); "
            f"≈ {s['estimate_100k_s'] / 60:.0f} min for 100k scenes), computed {self.meta['created']}"
        )


def load_prior(scenes_dir: str | Path) -> Prior:
    """The stored prior of a cache; raises when missing or computed for other content."""
    path = prior_path(scenes_dir)
    if not path.exists():
        raise CacheError(f"{path}: no prior; run `drift-data prior --scenes {scenes_dir}`")
    prior = Prior(path)
    if prior.meta.get("scenes_hash") != SceneCache(scenes_dir).content_hash:
        raise CacheError(
            f"{path}: computed for another cache content; rerun `drift-data prior --scenes {scenes_dir}`"
        )
    return prior


def draw_prior(scenes_dir: str | Path, token: str | None, out: str | Path) -> str:
    """PNG of one scene's prior set over its BEV map (``drift-data show`` style; paper Fig. 2)."""
    from drift.data.show import draw_bev, plt  # show.py selects the Agg backend first

    cache, prior = SceneCache(scenes_dir), load_prior(scenes_dir)
    if not len(cache):
        raise CacheError(f"{scenes_dir}: empty cache")
    token = token or cache.tokens[0]
    trajectories, count = prior.get(token)
    fig, ax = plt.subplots(figsize=(6.5, 6.5), dpi=130)
    draw_bev(ax, cache, token)
    colors = plt.get_cmap("viridis")(np.linspace(0, 1, max(count, 1)))
    for trajectory, color in zip(trajectories[:count], colors, strict=False):
        ax.plot(-trajectory[:, 1], trajectory[:, 0], color=color, lw=1.0, marker=".", ms=3,
                alpha=0.85, zorder=11)  # fmt: skip
    ax.plot([], [], color=colors[0], lw=1.0, label=f"prior ({count} of {len(trajectories)})")
    ax.legend(loc="lower left", fontsize=7, framealpha=0.8)
    row = prior.row(token)
    ax.set_title(f"{token}: {count} trajectories, {prior.admissible[row]} admissible", fontsize=9)
    atomic_write_with(out, lambda handle: fig.savefig(handle, format="png", bbox_inches="tight"))
    plt.close(fig)
    return str(out)
