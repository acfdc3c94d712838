"""Fast PDM scorer: many scenes at once, the same answers as the reference path.

:func:`score_batch` returns, for every (metric cache, trajectory) pair, the
:class:`~drift.scoring.pdm_score.Result` that :func:`~drift.scoring.pdm_score.score_v1` /
:func:`~drift.scoring.pdm_score.score_v2` return, computed for the whole batch together:

- one simulation for every proposal of every scene (:mod:`drift.scoring.fast_sim`; PDM-Closed and
  the human filter are simulated once per distinct cache, identical inputs once per call);
- geometry as batched shapely 2 predicates (:mod:`drift.scoring.fast_geom`): axis-aligned box
  filters in numpy (per track and proposal, then per step; per map polygon and proposal, then
  per step and point) find every candidate of the whole batch, and one vectorised GEOS call per
  kind of test (``intersects``, ``contains_xy``, ``distance``, ``line_locate_point``) decides
  them: the same predicates on the same coordinates as the reference path;
- the map areas (navsim.md §3.6) are computed only where a metric reads them: drivable-area
  corners and route-lane centres at every step, MULTIPLE_LANES and the rear axle in an
  intersection only at the (proposal, step) of an NC or TTC hit;
- NC and TTC keep NAVSIM's sequential ignore-list semantics (navsim.md §3.7, §3.10): every
  candidate hit is classified in numpy and the ignore lists are replayed in a loop over the hits
  only;
- DDC's windows, LK's counter, EP and the aggregation are numpy over the batch, written to give
  bit-identical floats (DDC's sums follow numpy's pairwise summation of the reference's slices);
- comfort and history comfort filter all agents together (:mod:`drift.scoring.fast_comfort`);
  the rare proposal whose value sits at a bound within rounding noise is recomputed exactly as
  the reference does; :func:`epdms_batch` does the same for the two-frame EC.

With ``solver="pinv"`` (default) the simulated states are bit-identical to the reference path
and every metric is equal; ``solver="solve"`` (batched LU instead of 40×40 SVDs) is faster and
leaves the states within ~1e-12 of the reference (no metric changed in the tests). The 0 / 0.5 /
1 metrics are equal, EP and the scores equal to the last bit in every test; the design only
relies on that for comfort and the nuPlan relative angle, where values within 1e-9 of a bound are
recomputed the reference's way (both clip its dot product to [−1, 1], navsim.md §3.7).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import shapely

from drift.data.map import CARPARK_AREA, INTERSECTION, LANE, LANE_CONNECTOR, ROADBLOCK
from drift.scoring import metrics as M
from drift.scoring.comfort import (
    HISTORY_INTERVAL_US,
    comfort,
    extended_comfort,
    history_comfort,
    history_states,
)
from drift.scoring.constants import (
    ANGULAR_ACCELERATION,
    ANGULAR_VELOCITY,
    HEADING,
    NUM_PROPOSAL_STATES,
    STEERING_RATE,
    VX,
    VY,
    X,
    Y,
)
from drift.scoring.ego import ego_centres, ego_corners
from drift.scoring.fast_comfort import comfort_batch, extended_comfort_batch
from drift.scoring.fast_geom import (
    boxes,
    contains_xy_pairs,
    csr,
    group_pairs,
    intersects_pairs,
    overlap,
    polygons_from_rings,
)
from drift.scoring.fast_sim import (
    agent_inputs,
    interpolate_batch,
    local_to_global_batch,
    sample_times_us,
    simulate_batch,
)
from drift.scoring.metric_cache import AGENT_CLASSES, MetricCache, Observation
from drift.scoring.pdm_score import (
    PROGRESS_THRESHOLD_M,
    TRAJECTORY_INTERVAL_S,
    V1_KEYS,
    V1_TTC_LAST_STEP,
    V1_WEIGHTS,
    V2_FILTERED,
    V2_MULTIPLIERS,
    V2_TTC_LAST_STEP,
    Result,
    _v2_score,
    check_poses,
)
from drift.scoring.simulation import reference_proposal_states

REF, AGENT, HUMAN = 0, 1, 2  # proposal roles
ANGLE_MARGIN = 1e-9  # rad: closer to 30° / 150° than this, the exact nuPlan angle is recomputed
_DRIVABLE = (ROADBLOCK, INTERSECTION, CARPARK_AREA)
_LANE_LIKE = (LANE, LANE_CONNECTOR)
DEFAULT_CHUNK = 256  # requests per internal batch (bounds memory; larger gains little)
# polygon classes of the map pass (columns of _Maps.klass)
_K_DRIVABLE, _K_ROUTE, _K_INTERSECTION, _K_LANE = range(4)


# ---- plan: which proposals each call simulates ------------------------------------------------
@dataclass
class _Plan:
    """The proposals of one version's batch, grouped by distinct cache (scene).

    Per scene u the proposals are [PDM-Closed, agents of u in request order, human?]."""

    version: str
    scenes: list[MetricCache]
    prop_scene: np.ndarray  # (P,)
    prop_role: np.ndarray  # (P,)
    request_prop: np.ndarray  # (R,) the agent proposal of each request
    ref_prop: np.ndarray  # (U,) PDM-Closed proposal of each scene
    human_prop: np.ndarray  # (U,) human proposal or −1
    inputs: np.ndarray  # (P, 41, 11) simulator references
    initial: np.ndarray  # (P, 11) initial ego state of each proposal


def _plan(
    caches: Sequence[MetricCache], poses_local: np.ndarray, version: str, human_filter: bool
) -> _Plan:
    """Distinct caches, proposal layout and simulator inputs (navsim.md §3.1–3.2, §4.2);
    poses_local (R, N, 3)."""
    index: dict[int, int] = {}
    scenes: list[MetricCache] = []
    request_scene = np.empty(len(caches), dtype=np.int64)
    for r, cache in enumerate(caches):
        u = index.setdefault(id(cache), len(scenes))
        if u == len(scenes):
            scenes.append(cache)
        request_scene[r] = u
    U = len(scenes)
    with_human = np.array(
        [version == "v2" and human_filter and c.human_trajectory is not None for c in scenes],
        dtype=bool,
    )
    agents_per_scene = np.bincount(request_scene, minlength=U)
    per_scene = 1 + agents_per_scene + with_human
    start = np.cumsum(per_scene) - per_scene
    P = int(per_scene.sum())
    prop_scene = np.repeat(np.arange(U), per_scene)
    prop_role = np.full(P, AGENT, dtype=np.int64)
    prop_role[start] = REF
    human_prop = np.where(with_human, start + per_scene - 1, -1)
    prop_role[human_prop[with_human]] = HUMAN
    # agents in request order within each scene
    order = np.argsort(request_scene, kind="stable")
    rank = np.empty(len(caches), dtype=np.int64)
    counts_before = np.cumsum(agents_per_scene) - agents_per_scene
    rank[order] = np.arange(len(caches)) - np.repeat(counts_before, agents_per_scene)
    request_prop = start[request_scene] + 1 + rank

    ego = np.stack([c.ego_state for c in scenes]).astype(np.float64)
    t0 = np.array([c.time_us for c in scenes], dtype=np.int64)
    inputs = np.empty((P, NUM_PROPOSAL_STATES, ego.shape[1]), dtype=np.float64)
    inputs[start] = _reference_inputs(scenes, t0)
    poses = np.asarray(poses_local, dtype=np.float64)
    if len(caches):
        origins = ego[request_scene][:, [X, Y, HEADING]]
        inputs[request_prop] = agent_inputs(
            ego[request_scene],
            t0[request_scene],
            local_to_global_batch(poses, origins),
            TRAJECTORY_INTERVAL_S,
        )
    if with_human.any():
        hs = np.flatnonzero(with_human)
        human = np.stack([np.asarray(scenes[u].human_trajectory, dtype=np.float64) for u in hs])
        inputs[human_prop[hs]] = agent_inputs(
            ego[hs],
            t0[hs],
            local_to_global_batch(human, ego[hs][:, [X, Y, HEADING]]),
            TRAJECTORY_INTERVAL_S,
        )
    return _Plan(
        version,
        scenes,
        prop_scene,
        prop_role,
        request_prop,
        start,
        human_prop,
        inputs,
        ego[prop_scene],
    )


def _reference_inputs(scenes: list[MetricCache], t0: np.ndarray) -> np.ndarray:
    """The cached PDM-Closed trajectories sampled at the 41 proposal times -> (U, 41, 11)."""
    shapes = {np.shape(c.pdm_states) for c in scenes}
    if len(shapes) == 1:
        return interpolate_batch(
            np.stack([c.pdm_times_us for c in scenes]),
            np.stack([c.pdm_states for c in scenes]).astype(np.float64),
            sample_times_us(t0),
        )
    return np.stack(
        [reference_proposal_states(c.pdm_times_us, c.pdm_states, c.time_us) for c in scenes]
    )


def _simulate_plans(plans: Sequence[_Plan], solver: str) -> list[np.ndarray]:
    """Simulate every proposal of every plan, identical inputs once -> per plan (P, 41, 11)."""
    keys: dict[bytes, int] = {}
    unique: list[int] = []
    where: list[np.ndarray] = []
    all_inputs = np.concatenate([p.inputs for p in plans])
    all_initial = np.concatenate([p.initial for p in plans])
    slot = np.empty(len(all_inputs), dtype=np.int64)
    for i in range(len(all_inputs)):
        key = all_inputs[i, :, :3].tobytes() + all_initial[i].tobytes()
        j = keys.setdefault(key, len(unique))
        if j == len(unique):
            unique.append(i)
        slot[i] = j
    simulated = simulate_batch(all_inputs[unique], all_initial[unique], solver)[slot]
    offset = 0
    for p in plans:
        where.append(simulated[offset : offset + len(p.inputs)])
        offset += len(p.inputs)
    return where


# ---- observation boxes of the whole batch -------------------------------------------------------
@dataclass
class _Boxes:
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


def _observation_boxes(
    observations: list[Observation], ego_states: np.ndarray, replay: bool
) -> _Boxes:
    """All boxes of all steps of all scenes; with ``replay`` NAVSIM's log-replay removal
    (navsim.md §4.6, :func:`drift.scoring.pdm_score.log_replay`)."""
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
    out = _Boxes(scene_a, step_a, track_a, corners_a, boxes(corners_a), polygons, made)
    out.index_tracks(len(observations))
    return out


def _unique_rows(*columns: np.ndarray) -> bool:
    """Whether the rows of the integer columns are pairwise distinct."""
    if len(columns[0]) < 2:
        return True
    order = np.lexsort(columns)
    stacked = np.stack([c[order] for c in columns])
    return bool((np.diff(stacked, axis=1) != 0).any(axis=0).all())


# ---- the map pass ---------------------------------------------------------------------------------
_CLASSES = 4  # drivable, route lane, intersection, lane-like (columns of _Maps.klass)


@dataclass
class _Maps:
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


def _maps(scenes: list[MetricCache]) -> _Maps:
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
    return _Maps(
        coords, sizes, box, klass_a, by_class, np.full(G, None, dtype=object), np.zeros(G, bool)
    )


def _contained(
    maps: _Maps, group_scene: np.ndarray, points: np.ndarray, cls: int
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


# ---- nuPlan relative angle ----------------------------------------------------------------------
def _relative_angles(poses: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``metrics._relative_angle`` for (n, 3) poses and (n, 2) points, the dot product clipped to
    [−1, 1] as there (navsim.md §3.7: a point on the heading line is 0° / 180°, not nuPlan's NaN
    when rounding pushes the dot product past ±1); values within ANGLE_MARGIN of 30° / 150°, and
    points on the rear axle (NaN), are recomputed with the reference function (whose BLAS dot
    products may round differently)."""
    if len(poses) == 0:
        return np.zeros(0)
    hx, hy = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    vx, vy = points[:, 0] - poses[:, 0], points[:, 1] - poses[:, 1]
    norm = np.sqrt(vx * vx + vy * vy)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = hx * (vx / norm) + hy * (vy / norm)
    angle = np.where(norm == 0, 0.0, np.arccos(np.clip(cos, -1.0, 1.0)))
    near = (
        (np.abs(angle - M.AHEAD_ANGLE) <= ANGLE_MARGIN)
        | (np.abs(angle - M.BEHIND_ANGLE) <= ANGLE_MARGIN)
        | (norm < 1e-100)
        | ~np.isfinite(angle)
    )
    for i in np.flatnonzero(near):
        angle[i] = M._relative_angle(poses[i], points[i])
    return angle


# ---- metric kernels ---------------------------------------------------------------------------------
def _ddc(d: np.ndarray) -> np.ndarray:
    """metrics.driving_direction_compliance from the masked step lengths d (P, T) -> (P,).

    The window sums d[p, max(0, t−10) : t+1].sum() replicate numpy's pairwise summation: fewer
    than 8 terms left to right from 0.0, 8…15 terms as eight partial sums combined in a tree and
    the rest added in order."""
    P, T = d.shape
    horizon = M.DDC_HORIZON + 1
    worst = np.full(P, -np.inf)

    def pairwise(cols: list[np.ndarray]) -> np.ndarray:
        if len(cols) < 8:
            total = np.zeros_like(cols[0])
            for c in cols:
                total = total + c
            return total
        r = cols[:8]
        total = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
        for c in cols[8:]:
            total = total + c
        return total

    for t in range(min(T, horizon - 1)):  # the short windows at the start
        worst = np.maximum(worst, pairwise([d[:, i] for i in range(t + 1)]))
    if T >= horizon:
        windows = np.lib.stride_tricks.sliding_window_view(d, horizon, axis=1)  # (P, T−10, 11)
        sums = pairwise([windows[..., i] for i in range(horizon)])
        worst = np.maximum(worst, sums.max(axis=1))
    return np.where(worst < M.DDC_COMPLIANCE, 1.0, np.where(worst < M.DDC_VIOLATION, 0.5, 0.0))


def _lane_keeping_batch(
    lines: np.ndarray, scene: np.ndarray, centres: np.ndarray, skip: np.ndarray
) -> np.ndarray:
    """LK (n,) of n proposals: scene (n,), centres (n, T, 2), skip (n, T) in an intersection.

    A run of 20 consecutive counted steps covers a multiple-of-20 position of the sequence of
    non-skipped steps; if the centre is within 0.5 m at each of those positions, LK = 1 without
    measuring the other steps."""
    n, T = skip.shape
    lk = np.ones(n)
    if n == 0:
        return lk
    position = np.cumsum(~skip, axis=1) - 1
    probe = ~skip & (position % M.LK_HORIZON == 0)
    pp, pt = np.nonzero(probe)
    dist = shapely.distance(lines[scene[pp]], shapely.points(centres[pp, pt]))
    full = np.unique(pp[dist > M.LK_DEVIATION])
    if len(full):
        dist = shapely.distance(
            np.repeat(lines[scene[full]], T), shapely.points(centres[full].reshape(-1, 2))
        ).reshape(-1, T)
        lk[full] = _lane_keeping(dist > M.LK_DEVIATION, skip[full])
    return lk


def _lane_keeping(off: np.ndarray, skip: np.ndarray) -> np.ndarray:
    """metrics.lane_keeping's counter: off (P, T) distance > 0.5, skip (P, T) in intersection."""
    counted = off & ~skip
    reset = ~off & ~skip
    c = np.cumsum(counted, axis=1)
    base = np.maximum.accumulate(np.where(reset, c, 0), axis=1)
    return np.where(((c - base) >= M.LK_HORIZON).any(axis=1), 0.0, 1.0)


@dataclass
class _Hits:
    prop: np.ndarray
    t: np.ndarray
    box: np.ndarray
    k: np.ndarray  # TTC offset index (0 for NC)


def _evaluate(plan: _Plan, states: np.ndarray) -> list[Result]:
    """Every metric of every proposal of the plan from its simulated states (P, 41, 11), then
    the reference's aggregation per request."""
    version = plan.version
    v2 = version == "v2"
    scenes = plan.scenes
    P, T = states.shape[:2]
    role, pscene = plan.prop_role, plan.prop_scene
    corners = ego_corners(states)  # (P, T, 4, 2)
    centres = ego_centres(states)  # (P, T, 2)
    ego_box = boxes(corners)  # (P, T, 4)
    speed = np.hypot(states[..., VX], states[..., VY])  # (P, T)
    observations = [c.observation for c in scenes]
    obs = _observation_boxes(observations, np.stack([c.ego_state for c in scenes]), v2)

    _, scene_start, scene_count = csr(pscene, len(scenes))  # proposals are grouped by scene
    # ---- NC candidates (navsim.md §3.7): every proposal, steps 0 … 40
    swept = np.concatenate([ego_box[..., :2].min(axis=1), ego_box[..., 2:].max(axis=1)], axis=1)
    nc_p, nc_b = obs.near(np.arange(P), pscene, swept)
    nc_t = obs.step[nc_b]
    keep = nc_t < T
    nc_p, nc_b, nc_t = nc_p[keep], nc_b[keep], nc_t[keep]
    keep = overlap(ego_box[nc_p, nc_t], obs.box[nc_b])
    nc_p, nc_b, nc_t = nc_p[keep], nc_b[keep], nc_t[keep]
    if len(nc_p):
        hit = intersects_pairs(shapely.polygons(corners[nc_p, nc_t]), obs.polygon(nc_b))
        nc_p, nc_b, nc_t = nc_p[hit], nc_b[hit], nc_t[hit]
    # ---- TTC candidates (navsim.md §3.10): agents and human, t = 0 … last, k ∈ {0, 3, 6, 9}
    last = V2_TTC_LAST_STEP if v2 else V1_TTC_LAST_STEP
    ttc_props = np.flatnonzero(role != REF)
    window = slice(0, last + 1)
    speed_t = speed[ttc_props, window]  # (n, last+1)
    heading = states[ttc_props, window, HEADING]
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=-1)  # (n, last+1, 2)
    velocity = speed_t[..., None] * direction  # speed·(cos θ, sin θ), as the reference
    # swept box: the ego box moved by 0 … 0.9 s along (the shifts are collinear and grow with k)
    far = velocity * (0.1 * M.TTC_OFFSETS[-1])
    box_t = ego_box[ttc_props, window]
    lo = box_t[..., :2] + np.minimum(far, 0.0)
    hi = box_t[..., 2:] + np.maximum(far, 0.0)
    swept = np.concatenate([lo.min(axis=1), hi.max(axis=1)], axis=1)
    row = np.full(P, -1)
    row[ttc_props] = np.arange(len(ttc_props))
    cand_p, cand_b = obs.near(ttc_props, pscene[ttc_props], swept)
    cand_step = obs.step[cand_b]
    tt_p, tt_b, tt_t, tt_k = [], [], [], []
    for ki, k in enumerate(M.TTC_OFFSETS):
        t = cand_step - k
        sel = np.flatnonzero((t >= 0) & (t <= last))
        p, b, t = cand_p[sel], cand_b[sel], t[sel]
        keep = speed_t[row[p], t] >= M.TTC_STOPPED_SPEED
        p, b, t = p[keep], b[keep], t[keep]
        shift = velocity[row[p], t] * (0.1 * k)  # (m, 2), the reference's shift
        keep = overlap(ego_box[p, t] + np.concatenate([shift, shift], axis=1), obs.box[b])
        p, b, t, shift = p[keep], b[keep], t[keep], shift[keep]
        if len(b):
            poly = shapely.polygons(corners[p, t] + shift[:, None, :])
            hit = intersects_pairs(poly, obs.polygon(b))
            p, b, t = p[hit], b[hit], t[hit]
        tt_p.append(p), tt_b.append(b), tt_t.append(t), tt_k.append(np.full(len(b), ki))
    tt_p, tt_b, tt_t, tt_k = (np.concatenate(a) for a in (tt_p, tt_b, tt_t, tt_k))

    # ---- ego areas (navsim.md §3.6), only where a metric reads them
    maps = _maps(scenes)
    g, st, k, _ = _contained(maps, pscene, corners, _K_DRIVABLE)
    corner_ok = np.zeros((P, T, 4), dtype=bool)
    corner_ok[g, st, k] = True
    non_drivable = corner_ok.sum(axis=-1) < 4  # (P, T)
    onc_props = np.flatnonzero((role == AGENT) if not v2 else np.ones(P, dtype=bool))
    g, st, _, _ = _contained(maps, pscene[onc_props], centres[onc_props][:, :, None], _K_ROUTE)
    on_route = np.zeros((len(onc_props), T), dtype=bool)
    on_route[g, st] = True
    oncoming = np.zeros((P, T), dtype=bool)
    oncoming[onc_props] = ~on_route
    centre_in_box = np.zeros((P, T), dtype=bool)
    if v2:
        g, st, _, _ = _contained(maps, pscene, centres[:, :, None], _K_INTERSECTION)
        centre_in_box[g, st] = True
    # MULTIPLE_LANES and the rear axle in an intersection: only at the (p, t) of NC / TTC hits
    hit_pt = np.unique(np.concatenate([nc_p * T + nc_t, tt_p * T + tt_t]))
    hp, ht = hit_pt // T, hit_pt % T
    ml_pt = np.zeros((P, T), dtype=bool)
    rear_pt = np.zeros((P, T), dtype=bool)
    if len(hp):
        g, _, _, lane = _contained(maps, pscene[hp], corners[hp, ht][:, None], _K_LANE)
        key, n_in = np.unique(g * max(len(maps.sizes), 1) + lane, return_counts=True)
        owner = key // max(len(maps.sizes), 1)
        touched = np.bincount(owner, minlength=len(hp))
        full = np.zeros(len(hp), dtype=bool)
        full[owner[n_in == 4]] = True
        ml_pt[hp, ht] = (touched > 1) & ~full
        g, _, _, _ = _contained(
            maps, pscene[hp], states[hp, ht][:, None, None, :2], _K_INTERSECTION
        )
        rear_pt[hp[g], ht[g]] = True

    # ---- NC (navsim.md §3.7)
    nc, collision_idx = _resolve_nc(
        observations, obs, states, corners, speed, non_drivable, ml_pt, nc_p, nc_t, nc_b, P
    )
    # ---- TTC (navsim.md §3.10)
    ttc, ttc_idx = _resolve_ttc(
        obs, states, non_drivable, ml_pt, rear_pt, tt_p, tt_t, tt_k, tt_b, P
    )
    ttc[role == REF] = np.nan  # not computed for PDM-Closed (never read)
    dac = (~non_drivable.any(axis=1)).astype(float)
    # ---- DDC (navsim.md §3.9, §4.1)
    step_len = np.linalg.norm(np.diff(centres, axis=1), axis=-1)
    d = np.concatenate([np.zeros((P, 1)), step_len], axis=1)
    d = np.where(oncoming, d, 0.0)
    if v2:
        d = np.where(centre_in_box, 0.0, d)
    ddc = np.full(P, np.nan)
    ddc[onc_props] = _ddc(d[onc_props])
    # ---- progress (navsim.md §3.11)
    lines = _centerlines(scenes)
    start_end = shapely.points(centres[:, [0, -1]].reshape(-1, 2))
    projected = shapely.line_locate_point(np.repeat(lines[pscene], 2), start_end).reshape(P, 2)
    raw = np.maximum(0.0, projected[:, 1] - projected[:, 0])

    agents = plan.request_prop
    if not v2:
        comfort_values = _comfort_v1(plan, states, agents)
        return _aggregate_v1(
            plan, nc, dac, ddc, ttc, raw, comfort_values, collision_idx, ttc_idx, states
        )

    # ---- TLC (navsim.md §4.1)
    tlc = _traffic_lights(observations, ego_box, corners, scene_start, scene_count, T)
    # ---- LK (navsim.md §4.1): agents and human
    lk = np.full(P, np.nan)
    lk_props = np.flatnonzero(role != REF)
    lk[lk_props] = _lane_keeping_batch(
        lines, pscene[lk_props], centres[lk_props], centre_in_box[lk_props]
    )
    hc = _history_comfort(plan, states, agents)
    return _aggregate_v2(plan, nc, dac, ddc, tlc, ttc, lk, raw, hc, collision_idx, ttc_idx, states)


def _centerlines(scenes: list[MetricCache]) -> np.ndarray:
    coords = [np.asarray(c.centerline, dtype=np.float64)[:, :2] for c in scenes]
    sizes = np.array([len(c) for c in coords])
    return shapely.linestrings(
        np.concatenate(coords), indices=np.repeat(np.arange(len(coords)), sizes)
    )


def _resolve_nc(
    observations: list[Observation],
    obs: _Boxes,
    states: np.ndarray,
    corners: np.ndarray,
    speed: np.ndarray,
    non_drivable: np.ndarray,
    multiple: np.ndarray,
    hp: np.ndarray,
    ht: np.ndarray,
    hb: np.ndarray,
    P: int,
) -> tuple[np.ndarray, np.ndarray]:
    """NC (P,) and first at-fault step (P,) from the hits (proposal hp, step ht, box hb) of the
    ego polygon: every hit classified in numpy (navsim.md §3.7), then the per-proposal ignore
    lists replayed in step order over the hits only."""
    nc = np.ones(P)
    first = np.full(P, -1)
    if len(hp) == 0:
        return nc, first
    track = obs.track[hb]
    scene = obs.scene[hb]
    if not _unique_rows(hp, ht, track):  # a track twice in one step: order would matter
        raise _Fallback
    is_agent = np.array(
        [observations[u].is_agent[i] for u, i in zip(scene, track, strict=True)], dtype=bool
    )
    first_speed = np.array(
        [observations[u].first_speed[i] for u, i in zip(scene, track, strict=True)]
    )
    agent_type = np.array(
        [observations[u].types[i] in AGENT_CLASSES for u, i in zip(scene, track, strict=True)],
        dtype=bool,
    )
    stopped_ego = speed[hp, ht] <= M.STOPPED_SPEED
    stopped_track = ~stopped_ego & (~is_agent | (first_speed <= M.STOPPED_SPEED))
    active = ~stopped_ego & ~stopped_track
    centroid = shapely.get_coordinates(shapely.centroid(obs.polygon(hb)))
    angle = np.zeros(len(hp))
    ia = np.flatnonzero(active)
    angle[ia] = _relative_angles(states[hp[ia], ht[ia]][:, [X, Y, HEADING]], centroid[ia])
    rear = active & (angle > M.BEHIND_ANGLE)
    front = np.zeros(len(hp), dtype=bool)
    ifr = np.flatnonzero(active & ~rear)
    if len(ifr):
        bumper = shapely.linestrings(corners[hp[ifr], ht[ifr]][:, [0, 3]])
        front[ifr] = shapely.intersects(bumper, obs.polygon(hb[ifr]))
    lateral = active & ~rear & ~front
    at_fault = front | stopped_track | (lateral & (multiple[hp, ht] | non_drivable[hp, ht]))
    value = np.where(agent_type, 0.0, 0.5)
    order = np.lexsort((ht, hp))
    ignored: set[tuple[int, int]] = set()
    for i in order:
        p = int(hp[i])
        key = (p, int(track[i]))
        if key in ignored:
            continue
        if at_fault[i]:
            nc[p] = min(nc[p], value[i])
            if first[p] < 0:
                first[p] = ht[i]
        else:
            ignored.add(key)
    return nc, first


def _resolve_ttc(
    obs: _Boxes,
    states: np.ndarray,
    non_drivable: np.ndarray,
    multiple: np.ndarray,
    rear_in: np.ndarray,
    hp: np.ndarray,
    ht: np.ndarray,
    hk: np.ndarray,
    hb: np.ndarray,
    P: int,
) -> tuple[np.ndarray, np.ndarray]:
    """TTC (P,) and its step (P,) from the hits (proposal hp, step ht, offset index hk, box hb at
    step ht + offset) of the projected ego polygon (navsim.md §3.10): violations decided in
    numpy, the temporary ignore lists replayed in (t, k) order over the hits only."""
    ttc = np.ones(P)
    first = np.full(P, -1)
    if len(hp) == 0:
        return ttc, first
    if not _unique_rows(hp, ht, hk, obs.track[hb]):
        raise _Fallback
    centroid = shapely.get_coordinates(shapely.centroid(obs.polygon(hb)))
    angle = _relative_angles(states[hp, ht][:, [X, Y, HEADING]], centroid)
    risky = multiple[hp, ht] | non_drivable[hp, ht] | rear_in[hp, ht]
    violated = (angle < M.AHEAD_ANGLE) | (risky & (angle <= M.BEHIND_ANGLE))
    track = obs.track[hb]
    order = np.lexsort((hk, ht, hp))
    ignored: set[tuple[int, int]] = set()
    done: set[int] = set()
    for i in order:
        p = int(hp[i])
        if p in done:
            continue
        key = (p, int(track[i]))
        if key in ignored:
            continue
        if violated[i]:
            ttc[p], first[p] = 0.0, ht[i]
            done.add(p)
        else:
            ignored.add(key)
    return ttc, first


def _traffic_lights(
    observations: list[Observation],
    ego_box: np.ndarray,
    corners: np.ndarray,
    scene_start: np.ndarray,
    scene_count: np.ndarray,
    T: int,
) -> np.ndarray:
    """TLC (P,): 0 if the ego polygon meets a red-light polygon at any step (navsim.md §4.1)."""
    tlc = np.ones(len(ego_box))
    rings, scene, step = [], [], []
    for u, obs in enumerate(observations):
        for t, (_, polys) in enumerate(obs.red_lights[:T]):
            rings.extend(polys)
            scene.extend([u] * len(polys))
            step.extend([t] * len(polys))
    if not rings:
        return tlc
    sizes = np.fromiter((len(r) for r in rings), dtype=np.int64, count=len(rings))
    coords = np.concatenate(rings).astype(np.float64, copy=False).reshape(-1, 2)
    first = np.cumsum(sizes) - sizes
    red_box = np.concatenate(
        [np.minimum.reduceat(coords, first, axis=0), np.maximum.reduceat(coords, first, axis=0)],
        axis=1,
    )
    items, p = group_pairs(np.array(scene), scene_start, scene_count)
    t = np.array(step)[items]
    ok = overlap(ego_box[p, t], red_box[items])
    p, t, items = p[ok], t[ok], items[ok]
    if len(p):
        need, inverse = np.unique(items, return_inverse=True)
        red = polygons_from_rings([rings[i] for i in need])
        hit = shapely.intersects(shapely.polygons(corners[p, t]), red[inverse])
        tlc[np.unique(p[hit])] = 0.0
    return tlc


class _Fallback(Exception):
    """A batch the fast kernels do not cover exactly (duplicate track ids in a step)."""


# ---- comfort ---------------------------------------------------------------------------------------
def _comfort_v1(plan: _Plan, states: np.ndarray, agents: np.ndarray) -> np.ndarray:
    values, uncertain = comfort_batch(states[agents], "v1")
    for r in np.flatnonzero(uncertain):  # the reference's own batch: [PDM-Closed, agent]
        ref = plan.ref_prop[plan.prop_scene[agents[r]]]
        values[r] = comfort(states[[ref, agents[r]]], "v1")[1]
    return values


def _histories(plan: _Plan) -> list[np.ndarray | None]:
    """``comfort.history_states`` of every scene (None without a past), batched where the pasts
    have the same shape (row-wise the same interpolation)."""
    out: list[np.ndarray | None] = [None] * len(plan.scenes)
    groups: dict[tuple, list[int]] = {}
    for u, cache in enumerate(plan.scenes):
        if cache.past_states is None:
            continue
        times = np.asarray(cache.past_times_us, dtype=np.int64)
        count = len(range(int(times[0]), int(times[-1]), HISTORY_INTERVAL_US))
        groups.setdefault((np.shape(cache.past_states), len(times), count), []).append(u)
    for (_, _, count), members in groups.items():
        if count < 2:
            for u in members:
                cache = plan.scenes[u]
                out[u] = history_states(cache.past_times_us, cache.past_states)
            continue
        times = np.stack([np.asarray(plan.scenes[u].past_times_us, np.int64) for u in members])
        past = np.stack([np.asarray(plan.scenes[u].past_states, np.float64) for u in members])
        samples = times[:, :1] + HISTORY_INTERVAL_US * np.arange(count, dtype=np.int64)
        states = interpolate_batch(times, past, samples)[:, :-1]
        states[..., [STEERING_RATE, ANGULAR_VELOCITY, ANGULAR_ACCELERATION]] = 0.0
        for j, u in enumerate(members):
            out[u] = states[j]
    return out


def _history_comfort(plan: _Plan, states: np.ndarray, agents: np.ndarray) -> np.ndarray:
    histories = _histories(plan)
    scene = plan.prop_scene[agents]
    hc = np.ones(len(agents))
    with_history = np.array([histories[u] is not None for u in scene], dtype=bool)
    idx = np.flatnonzero(with_history)
    if len(idx) == 0:
        return hc
    shapes = {histories[scene[i]].shape for i in idx}
    if len(shapes) == 1:
        past = np.stack([histories[scene[i]] for i in idx])
        values, uncertain = comfort_batch(np.concatenate([past, states[agents[idx]]], axis=1), "v2")
    else:
        values = np.zeros(len(idx))
        uncertain = np.ones(len(idx), dtype=bool)  # computed below, as the reference does
    for j in np.flatnonzero(uncertain):
        i = idx[j]
        ref = plan.ref_prop[scene[i]]
        values[j] = history_comfort(histories[scene[i]], states[[ref, agents[i]]])[1]
    hc[idx] = values
    return hc


# ---- aggregation (navsim.md §3.13, §4.1–4.3) ---------------------------------------------------------
def _aggregate_v1(
    plan: _Plan,
    nc: np.ndarray,
    dac: np.ndarray,
    ddc: np.ndarray,
    ttc: np.ndarray,
    raw: np.ndarray,
    comfort_values: np.ndarray,
    collision_idx: np.ndarray,
    ttc_idx: np.ndarray,
    states: np.ndarray,
) -> list[Result]:
    a = plan.request_prop
    ref = plan.ref_prop[plan.prop_scene[a]]
    multiplier_a, multiplier_r = nc[a] * dac[a], nc[ref] * dac[ref]
    masked_a, masked_r = raw[a] * multiplier_a, raw[ref] * multiplier_r
    best = np.maximum(masked_r, masked_a)
    with np.errstate(invalid="ignore", divide="ignore"):
        ep = np.where(
            best > PROGRESS_THRESHOLD_M, masked_a / best, np.where(multiplier_a == 0, 0.0, 1.0)
        )
    columns = {
        "no_at_fault_collisions": nc[a],
        "drivable_area_compliance": dac[a],
        "driving_direction_compliance": ddc[a],
        "ego_progress": ep,
        "time_to_collision_within_bound": ttc[a],
        "comfort": comfort_values,
    }
    weighted = sum(w * columns[k] for k, w in V1_WEIGHTS.items()) / sum(V1_WEIGHTS.values())
    score = nc[a] * dac[a] * weighted
    results = []
    for r, p in enumerate(a):
        results.append(
            Result(
                {k: float(columns[k][r]) for k in V1_KEYS},
                float(score[r]),
                states[p].copy(),
                float(raw[p]),
                int(collision_idx[p]),
                int(ttc_idx[p]),
            )
        )
    return results


def _aggregate_v2(
    plan: _Plan,
    nc: np.ndarray,
    dac: np.ndarray,
    ddc: np.ndarray,
    tlc: np.ndarray,
    ttc: np.ndarray,
    lk: np.ndarray,
    raw: np.ndarray,
    hc: np.ndarray,
    collision_idx: np.ndarray,
    ttc_idx: np.ndarray,
    states: np.ndarray,
) -> list[Result]:
    multiplier = ((nc * dac) * ddc) * tlc  # np.prod over the four, in order

    def ep_of(props: np.ndarray, best: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(best > PROGRESS_THRESHOLD_M, np.clip(raw[props] / best, 0, 1), 1.0)

    a = plan.request_prop
    ref = plan.ref_prop[plan.prop_scene[a]]
    best = np.maximum(raw[ref] * multiplier[ref], raw[a] * multiplier[a])
    columns = {
        "no_at_fault_collisions": nc[a],
        "drivable_area_compliance": dac[a],
        "driving_direction_compliance": ddc[a],
        "traffic_light_compliance": tlc[a],
        "ego_progress": ep_of(a, best),
        "time_to_collision_within_bound": ttc[a],
        "lane_keeping": lk[a],
        "history_comfort": hc,
    }
    human = plan.human_prop[plan.prop_scene[a]]
    has_human = human >= 0
    h = np.where(has_human, human, 0)
    human_columns = {
        "no_at_fault_collisions": nc[h],
        "drivable_area_compliance": dac[h],
        "driving_direction_compliance": ddc[h],
        "traffic_light_compliance": tlc[h],
        "ego_progress": ep_of(h, raw[h] * multiplier[h]),
        "time_to_collision_within_bound": ttc[h],
        "lane_keeping": lk[h],
        "history_comfort": np.ones(len(a)),  # the human is scored without history
    }
    results = []
    for r, p in enumerate(a):
        metrics = {k: float(columns[k][r]) for k in V2_FILTERED}
        pdm_score = _v2_score(metrics, math.nan)  # before the human filter (navsim.md §4.1)
        if has_human[r]:
            for key in V2_FILTERED:
                if human_columns[key][r] == 0:
                    metrics[key] = 1.0
        result = Result(
            metrics,
            pdm_score,
            states[p].copy(),
            float(raw[p]),
            int(collision_idx[p]),
            int(ttc_idx[p]),
        )
        result.metrics["multiplicative_metrics_prod"] = float(
            np.prod([metrics[k] for k in V2_MULTIPLIERS])
        )
        results.append(result)
    return results


# ---- public API ------------------------------------------------------------------------------------------
def _reference(
    caches: Sequence[MetricCache], poses: np.ndarray, version: str, human_filter: bool
) -> list[Result]:
    from drift.scoring.pdm_score import score_v1, score_v2

    if version == "v1":
        return [score_v1(c, p) for c, p in zip(caches, poses, strict=True)]
    return [score_v2(c, p, human_filter) for c, p in zip(caches, poses, strict=True)]


def score_batch(
    caches: Sequence[MetricCache],
    poses_local: np.ndarray,
    version: str,
    human_filter: bool = True,
    solver: str = "pinv",
    chunk: int = DEFAULT_CHUNK,
) -> list[Result]:
    """Score trajectory r on caches[r] for every r, exactly as ``score_v1`` / ``score_v2``.

    caches: R metric caches (repeats allowed: PDM-Closed and the human are simulated once per
    distinct object); poses_local (R, 8, 3) local rear-axle poses at 0.5 … 4.0 s; version "v1"
    or "v2"; human_filter as in ``score_v2``; solver "pinv" (bit-identical simulation) or
    "solve" (faster); chunk: requests per internal batch. Returns R Results, the same fields as
    the reference path (v2 without EC: see :func:`drift.scoring.pdm_score.epdms`).
    """
    return score_versions({version: (caches, poses_local)}, human_filter, solver, chunk)[version]


def score_versions(
    requests: dict[str, tuple[Sequence[MetricCache], np.ndarray]],
    human_filter: bool = True,
    solver: str = "pinv",
    chunk: int = DEFAULT_CHUNK,
) -> dict[str, list[Result]]:
    """Several versions at once, e.g. {"v1": (caches_v1, poses), "v2": (caches_v2, poses)} ->
    {"v1": [Result], "v2": [Result]}: inside each chunk, proposals with identical simulator inputs
    (the agent's, PDM-Closed's, across versions) are simulated once."""
    for version in requests:
        if version not in ("v1", "v2"):
            raise ValueError(f"unknown version {version!r} (expected 'v1' or 'v2')")
    prepared = {}
    for version, (caches, poses) in requests.items():
        caches = list(caches)
        poses = np.asarray(poses, dtype=np.float64)
        if len(poses) != len(caches):
            raise ValueError(f"{version}: {len(caches)} caches but {len(poses)} trajectories")
        check_poses([c.token for c in caches], poses)
        prepared[version] = (caches, poses.reshape(len(caches), -1, 3) if len(caches) else poses)
    out: dict[str, list[Result]] = {v: [] for v in prepared}
    longest = max((len(c) for c, _ in prepared.values()), default=0)
    step = max(1, int(chunk))
    for lo in range(0, longest, step):
        part = {
            v: (c[lo : lo + step], p[lo : lo + step])
            for v, (c, p) in prepared.items()
            if len(c) > lo
        }
        for version, results in _score_chunk(part, human_filter, solver).items():
            out[version].extend(results)
    return out


def _score_chunk(
    requests: dict[str, tuple[list[MetricCache], np.ndarray]], human_filter: bool, solver: str
) -> dict[str, list[Result]]:
    plans = [_plan(c, p, v, human_filter) for v, (c, p) in requests.items()]
    states = _simulate_plans(plans, solver)
    out = {}
    for plan, sim, (version, (caches, poses)) in zip(plans, states, requests.items(), strict=True):
        try:
            out[version] = _evaluate(plan, sim)
        except _Fallback:  # not expected from NAVSIM data; the reference path is exact
            out[version] = _reference(caches, poses, version, human_filter)
    return out


def epdms_batch(
    results: Sequence[Result], predecessors: Sequence[Result | None]
) -> list[tuple[float, float]]:
    """:func:`drift.scoring.pdm_score.epdms` of many v2 results at once: (EC, final EPDMS) of
    each result given its predecessor's result (None: EC = NaN, its weight dropped)."""
    if len(results) != len(predecessors):
        raise ValueError(f"{len(results)} results but {len(predecessors)} predecessors")
    ec = np.full(len(results), np.nan)
    pairs = [i for i, p in enumerate(predecessors) if p is not None]
    shapes = {results[i].simulated.shape for i in pairs} | {
        predecessors[i].simulated.shape for i in pairs
    }
    if pairs and len(shapes) == 1:
        current = np.stack([results[i].simulated for i in pairs])
        previous = np.stack([predecessors[i].simulated for i in pairs])
        values, uncertain = extended_comfort_batch(current, previous)
        for j in np.flatnonzero(uncertain):  # within rounding noise of a threshold
            values[j] = extended_comfort(current[j], previous[j])
        ec[pairs] = values
    else:
        for i in pairs:
            ec[i] = extended_comfort(results[i].simulated, predecessors[i].simulated)
    return [(float(e), _v2_score(r.metrics, float(e))) for e, r in zip(ec, results, strict=True)]


__all__ = ["epdms_batch", "score_batch", "score_versions"]
