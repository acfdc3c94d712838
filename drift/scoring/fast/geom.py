"""Geometry of the fast scorer: batched shapely 2 predicates over many scenes at once, and the
observation boxes and map polygons of a whole batch they run on.

Every exact test is the same GEOS predicate the reference path (:mod:`drift.scoring.reference.metrics`)
calls, on the same coordinates: ``contains_xy`` for point-in-polygon, ``intersects`` for
polygon overlap, ``line_locate_point`` / ``distance`` for the centerline. What is batched is
the candidate search: axis-aligned boxes in numpy (a conservative filter: the box of a polygon
is the min / max of its own coordinates, so overlapping polygons always have overlapping
boxes). Shapely's STRtree is not used: querying it needs a GEOS point per ego corner, and
building those costs more than the box filters.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import shapely

from drift.data.map import CARPARK_AREA, INTERSECTION, LANE, LANE_CONNECTOR, ROADBLOCK
from drift.scoring.ego import ego_corners
from drift.scoring.metric_cache import MetricCache, Observation

# polygon classes of the map pass (columns of Maps.klass)
K_DRIVABLE, K_ROUTE, K_INTERSECTION, K_LANE = range(4)

FLOAT = np.float64


def polygons_from_rings(rings: Sequence[np.ndarray]) -> np.ndarray:
    """Ragged rings [(K_i, 2)] -> (n,) shapely Polygons, as ``Polygon(ring)`` builds them."""
    if len(rings) == 0:
        return np.empty(0, dtype=object)
    sizes = np.fromiter((len(r) for r in rings), dtype=np.int64, count=len(rings))
    coords = np.concatenate([np.asarray(r, dtype=FLOAT).reshape(-1, 2) for r in rings])
    indices = np.repeat(np.arange(len(rings)), sizes)
    return shapely.polygons(shapely.linearrings(coords, indices=indices))


def boxes(corners: np.ndarray) -> np.ndarray:
    """(..., K, 2) polygon vertices -> (..., 4) axis-aligned boxes (min x, min y, max x, max y)."""
    k = corners.shape[-2]
    if k == 1:
        return np.concatenate([corners[..., 0, :], corners[..., 0, :]], axis=-1)
    if k == 4:  # element-wise minima are much faster than a reduction over a short axis
        c = [corners[..., i, :] for i in range(4)]
        lo = np.minimum(np.minimum(c[0], c[1]), np.minimum(c[2], c[3]))
        hi = np.maximum(np.maximum(c[0], c[1]), np.maximum(c[2], c[3]))
    else:
        lo = corners.min(axis=-2)
        hi = corners.max(axis=-2)
    return np.concatenate([lo, hi], axis=-1)


def overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Closed overlap of boxes (..., 4) and (..., 4) -> (...) bool."""
    return (
        (a[..., 0] <= b[..., 2])
        & (b[..., 0] <= a[..., 2])
        & (a[..., 1] <= b[..., 3])
        & (b[..., 1] <= a[..., 3])
    )


def group_pairs(
    keys: np.ndarray, starts: np.ndarray, counts: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """For every item i with group keys[i], pair it with each member starts[g] … starts[g] +
    counts[g] − 1 of its group -> (item indices, member indices), both (Σ counts[keys],)."""
    reps = counts[keys]
    items = np.repeat(np.arange(len(keys)), reps)
    if len(items) == 0:
        return items, items.copy()
    offsets = np.arange(len(items)) - np.repeat(np.cumsum(reps) - reps, reps)
    return items, starts[keys][items] + offsets


def csr(groups: np.ndarray, num_groups: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Members sorted by group -> (order, starts (G,), counts (G,)): members of g are
    order[starts[g] : starts[g] + counts[g]]."""
    order = np.argsort(groups, kind="stable")
    counts = np.bincount(groups, minlength=num_groups)
    starts = np.cumsum(counts) - counts
    return order, starts, counts


def contains_xy_pairs(polygons: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Strict point-in-polygon for pairs: polygons[i] (n,) contains xy[i] (n, 2) (the reference's
    ``shapely.contains_xy``, i.e. ``shapely.vectorized.contains`` semantics)."""
    if len(polygons) == 0:
        return np.zeros(0, dtype=bool)
    return shapely.contains_xy(polygons, xy[:, 0], xy[:, 1])


def intersects_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Element-wise ``intersects`` of two geometry arrays (empty-safe)."""
    if len(a) == 0:
        return np.zeros(0, dtype=bool)
    return shapely.intersects(a, b)


# ---- observation boxes of the whole batch -------------------------------------------------------
@dataclass
class Boxes:
    """Every observation box of the batch (one row per (scene, step, track)), with its
    GEOS polygon built on demand and an index of the boxes of each track."""

    scene: np.ndarray  # (B,)
    step: np.ndarray  # (B,)
    track: np.ndarray  # (B,) track index within its scene's observation
    corners: np.ndarray  # (B, 4, 2)
    box: np.ndarray  # (B, 4) axis-aligned
    polygons: np.ndarray  # (B,) object, built on demand
    made: np.ndarray  # (B,) bool: polygons[i] exists
    # the boxes of every (scene, track), step by step: order[first[j] : first[j] + count[j]]
    order: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    track_first: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    track_count: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    track_box: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # over all steps
    scene_track_start: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    scene_track_count: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def index_tracks(self, num_scenes: int) -> None:
        # boxes come step after step within a scene: a stable sort by (scene, track) keeps steps
        width = int(self.track.max()) + 1 if len(self.track) else 1
        self.order = np.argsort(self.scene * width + self.track, kind="stable")
        scene, track = self.scene[self.order], self.track[self.order]
        new = np.ones(len(scene), dtype=bool)
        new[1:] = (scene[1:] != scene[:-1]) | (track[1:] != track[:-1])
        self.track_first = np.flatnonzero(new)
        self.track_count = np.diff(np.append(self.track_first, len(scene)))
        if len(scene):
            b = self.box[self.order]
            self.track_box = np.concatenate(
                [
                    np.minimum.reduceat(b[:, :2], self.track_first, axis=0),
                    np.maximum.reduceat(b[:, 2:], self.track_first, axis=0),
                ],
                axis=1,
            )
        else:
            self.track_box = np.zeros((0, 4))
        track_scene = scene[self.track_first]
        _, self.scene_track_start, self.scene_track_count = csr(track_scene, num_scenes)

    def polygon(self, index: np.ndarray) -> np.ndarray:
        missing = index[~self.made[index]]
        if len(missing):
            missing = np.unique(missing)
            self.polygons[missing] = shapely.polygons(self.corners[missing])
            self.made[missing] = True
        return self.polygons[index]

    def near(
        self, props: np.ndarray, prop_scene: np.ndarray, swept: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(proposal, box) of every box whose track's box over all steps meets the proposal's
        swept box (n, 4); props (n,) proposal ids, prop_scene (n,) their scenes."""
        items, tracks = group_pairs(prop_scene, self.scene_track_start, self.scene_track_count)
        ok = overlap(swept[items], self.track_box[tracks])
        items, tracks = items[ok], tracks[ok]
        pair, position = group_pairs(tracks, self.track_first, self.track_count)
        return props[items[pair]], self.order[position]


def _steps_arrays(obs: Observation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(track ids (n,), step (n,), corners (n, 4, 2)) of every box of every step."""
    lengths = [len(ids) for ids, _ in obs.steps]
    step = np.repeat(np.arange(len(lengths)), lengths)
    if not obs.steps:
        return np.zeros(0, np.int64), step, np.zeros((0, 4, 2))
    try:
        ids = np.concatenate([ids for ids, _ in obs.steps])
        corners = np.concatenate([c for _, c in obs.steps])
        if corners.shape[1:] != (4, 2) or len(corners) != len(ids):
            raise ValueError
    except ValueError:
        ids = np.concatenate([np.asarray(i).reshape(-1) for i, _ in obs.steps])
        corners = np.concatenate([np.asarray(c).reshape(-1, 4, 2) for _, c in obs.steps])
    return ids.astype(np.int64, copy=False), step, corners.astype(np.float64, copy=False)


def observation_boxes(
    observations: list[Observation], ego_states: np.ndarray, replay: bool
) -> Boxes:
    """All boxes of all steps of all scenes; with ``replay`` NAVSIM's log-replay removal
    (navsim.md §4.6, :func:`drift.scoring.reference.pdm_score.log_replay`)."""
    parts = [_steps_arrays(obs) for obs in observations]
    sizes = [len(p[0]) for p in parts]
    scene_a = np.repeat(np.arange(len(parts)), sizes)
    track_a = np.concatenate([p[0] for p in parts]) if parts else np.zeros(0, np.int64)
    step_a = np.concatenate([p[1] for p in parts]) if parts else np.zeros(0, np.int64)
    corners_a = np.concatenate([p[2] for p in parts]) if parts else np.zeros((0, 4, 2))
    polygons = np.full(len(scene_a), None, dtype=object)
    made = np.zeros(len(scene_a), dtype=bool)
    if replay and len(scene_a):
        first = np.flatnonzero(step_a == 0)
        if len(first):
            ego = shapely.polygons(ego_corners(ego_states))
            polygons[first] = shapely.polygons(corners_a[first])
            made[first] = True
            hit = shapely.intersects(ego[scene_a[first]], polygons[first])
            if hit.any():
                width = int(track_a.max()) + 1
                removed = np.unique(scene_a[first[hit]] * width + track_a[first[hit]])
                keep = ~np.isin(scene_a * width + track_a, removed)
                scene_a, step_a, track_a = scene_a[keep], step_a[keep], track_a[keep]
                corners_a, polygons, made = corners_a[keep], polygons[keep], made[keep]
    out = Boxes(scene_a, step_a, track_a, corners_a, boxes(corners_a), polygons, made)
    out.index_tracks(len(observations))
    return out


def unique_rows(*columns: np.ndarray) -> bool:
    """Whether the rows of the integer columns are pairwise distinct."""
    if len(columns[0]) < 2:
        return True
    order = np.lexsort(columns)
    stacked = np.stack([c[order] for c in columns])
    return bool((np.diff(stacked, axis=1) != 0).any(axis=0).all())


# ---- the map pass ---------------------------------------------------------------------------------
_CLASSES = 4  # drivable, route lane, intersection, lane-like (columns of Maps.klass)


@dataclass
class Maps:
    """The drivable-map polygons of every scene of the batch (GEOS objects built on demand)."""

    coords: np.ndarray  # (Σ K_i, 2) every ring's vertices, ring after ring
    sizes: np.ndarray  # (G,) K_i
    box: np.ndarray  # (G, 4) axis-aligned boxes
    klass: np.ndarray  # (G, 4) bool
    by_class: list[tuple[np.ndarray, np.ndarray, np.ndarray]]  # per class: ids sorted by scene, CSR
    polygons: np.ndarray  # (G,) object
    made: np.ndarray  # (G,) bool

    def polygon(self, index: np.ndarray) -> np.ndarray:
        missing = np.unique(index[~self.made[index]])
        if len(missing):
            self.made[missing] = True
            first = np.cumsum(self.sizes) - self.sizes
            take = np.concatenate([np.arange(first[i], first[i] + self.sizes[i]) for i in missing])
            made = shapely.polygons(
                shapely.linearrings(
                    self.coords[take],
                    indices=np.repeat(np.arange(len(missing)), self.sizes[missing]),
                )
            )
            shapely.prepare(made)
            self.polygons[missing] = made
        return self.polygons[index]


_TYPE_CLASS = {
    ROADBLOCK: (True, False, False, False),
    INTERSECTION: (True, False, True, False),
    CARPARK_AREA: (True, False, False, False),
    LANE: (False, False, False, True),
    LANE_CONNECTOR: (False, False, False, True),
}
_NO_CLASS = (False, False, False, False)


def _class_of(map_type: str) -> tuple[bool, ...]:
    return _TYPE_CLASS.get(map_type, _NO_CLASS)


def build_maps(scenes: list[MetricCache]) -> Maps:
    rings: list[np.ndarray] = []
    klass: list[tuple[bool, ...]] = []
    route_flag: list[bool] = []
    counts = []
    for cache in scenes:
        rings.extend(cache.map_polygons)
        klass.extend(map(_class_of, cache.map_types))
        route_flag.extend(map(set(cache.route_lane_ids).__contains__, cache.map_ids))
        counts.append(len(cache.map_polygons))
    G = len(rings)
    scene_a = np.repeat(np.arange(len(scenes)), counts)
    if G:
        sizes = np.fromiter(map(len, rings), dtype=np.int64, count=G)
        coords = np.concatenate(rings).astype(np.float64, copy=False).reshape(-1, 2)
        first = np.cumsum(sizes) - sizes
        box = np.concatenate(
            [
                np.minimum.reduceat(coords, first, axis=0),
                np.maximum.reduceat(coords, first, axis=0),
            ],
            axis=1,
        )
        klass_a = np.array(klass, dtype=bool).reshape(G, _CLASSES)
        klass_a[:, 1] = klass_a[:, 3] & np.array(route_flag, dtype=bool)
    else:
        coords, sizes = np.zeros((0, 2)), np.zeros(0, np.int64)
        box, klass_a = np.zeros((0, 4)), np.zeros((0, _CLASSES), bool)
    by_class = []
    for c in range(_CLASSES):
        ids = np.flatnonzero(klass_a[:, c])
        order, starts, counts_c = csr(scene_a[ids], len(scenes))
        by_class.append((ids[order], starts, counts_c))
    return Maps(
        coords, sizes, box, klass_a, by_class, np.full(G, None, dtype=object), np.zeros(G, bool)
    )


def map_key(cache: MetricCache) -> tuple:
    """What :func:`build_maps` reads of a cache, by identity of its polygon arrays: caches built
    from one map crop (the v1 and v2 caches of a scene, the windows of one ego run) hold the same
    array objects, and equal keys give equal map rows (the objects are alive while a call runs)."""
    return (
        tuple(map(id, cache.map_polygons)),
        tuple(cache.map_types),
        tuple(cache.map_ids),
        tuple(cache.route_lane_ids),
    )


def shared_maps(groups: Sequence[Sequence[MetricCache]]) -> tuple[Maps, list[np.ndarray]]:
    """One :class:`Maps` over the distinct map crops of several scene lists (e.g. the v1 and v2
    plans of one call) and, per list, the (U,) row of each scene in it: pass ``rows[pscene]``
    where a kernel takes the scene of each proposal. Every GEOS polygon is built (and prepared)
    once for all of them."""
    index: dict[tuple, int] = {}
    distinct: list[MetricCache] = []
    rows = []
    for scenes in groups:
        row = np.empty(len(scenes), dtype=np.int64)
        for u, cache in enumerate(scenes):
            j = index.setdefault(map_key(cache), len(distinct))
            if j == len(distinct):
                distinct.append(cache)
            row[u] = j
        rows.append(row)
    return build_maps(distinct), rows


def contained(
    maps: Maps, group_scene: np.ndarray, points: np.ndarray, cls: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Strict point-in-polygon of point groups against the class-``cls`` polygons of their scene.

    group_scene (n,), points (n, S, K, 2): S steps of K points each (a proposal's corners, say)
    -> (group, step, point, polygon) of every containing pair. Candidates are narrowed by boxes
    per group, per step and per point before GEOS ``contains_xy`` decides."""
    n, S, K = points.shape[:3]
    empty = np.zeros(0, dtype=np.int64)
    if n == 0:
        return empty, empty, empty, empty
    ids, starts, counts = maps.by_class[cls]
    g, members = group_pairs(group_scene, starts, counts)
    poly = ids[members]
    keep = overlap(boxes(points.reshape(n, S * K, 2))[g], maps.box[poly])
    g, poly = g[keep], poly[keep]
    s = np.zeros(len(g), dtype=np.int64)
    if S > 1:
        g, s, poly = np.repeat(g, S), np.tile(np.arange(S), len(g)), np.repeat(poly, S)
        keep = overlap(boxes(points)[g, s], maps.box[poly])
        g, s, poly = g[keep], s[keep], poly[keep]
    xy = points[g, s]  # (m, K, 2)
    b = maps.box[poly][:, None, :]  # (m, 1, 4)
    # strict: a point on its polygon's box boundary is not in the polygon's interior
    within = (
        (b[..., 0] < xy[..., 0])
        & (xy[..., 0] < b[..., 2])
        & (b[..., 1] < xy[..., 1])
        & (xy[..., 1] < b[..., 3])
    )
    i, k = np.nonzero(within)
    g, s, poly, xy = g[i], s[i], poly[i], xy[i, k]
    if len(g) == 0:
        return empty, empty, empty, empty
    inside = contains_xy_pairs(maps.polygon(poly), xy)
    return g[inside], s[inside], k[inside], poly[inside]


def centerlines(scenes: list[MetricCache]) -> np.ndarray:
    coords = [np.asarray(c.centerline, dtype=np.float64)[:, :2] for c in scenes]
    sizes = np.array([len(c) for c in coords])
    return shapely.linestrings(
        np.concatenate(coords), indices=np.repeat(np.arange(len(coords)), sizes)
    )
