"""Choosing one scene's prior set: which candidates are admissible (inside the scene's drivable
area, :class:`TiledArea`) and which 32 of them (farthest-point sampling, seeded per scene); the
rule is written out in ``drift.data.prior``'s docstring. Pure geometry: no files written here.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import numpy as np
import shapely

from drift.data.cache import SceneCache
from drift.data.geometry import local_to_global
from drift.data.scene import NUM_TRAJECTORY_POSES
from drift.errors import DriftError

NUM_PRIOR_TRAJECTORIES = 32  # paper §IV-A: "32 diverse trajectories are selected" per scene
PRIOR_VERSION = 1  # bump when the selection rule changes: stored priors are then recomputed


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


_AREAS: dict[tuple[str, str, str], TiledArea] = {}


def drivable_area(scenes_dir: str, map_name: str, map_sha256: str = "") -> TiledArea:
    """The tiled drivable area of one network of a cache, built once per process and map file
    (``map_sha256`` from the manifest keys it, so a rebuilt map is never served stale)."""
    key = (scenes_dir, map_name, map_sha256)
    if key not in _AREAS:
        _AREAS[key] = TiledArea(SceneCache(scenes_dir).map(map_name).drivable_area())
    return _AREAS[key]


def forget_areas() -> None:
    """Drop the tiled areas this process built (big city maps are not kept after a build)."""
    _AREAS.clear()
