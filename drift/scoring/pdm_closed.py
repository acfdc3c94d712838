"""NAVSIM's PDM-Closed reference planner on MapLayers (navsim.md §3.14; NAVSIM v1.1 pdm_planner).

What ``MetricCacheProcessor.compute_metric_cache`` runs once per scene, step by step:

1. route correction (:mod:`drift.scoring.route_correction`);
2. the drivable map, 100 m around the ego centre (:func:`drift.scoring.metric_cache.drivable_map`);
3. the starting lane and 4. the centerline (Dijkstra over the route lanes, PDMPath);
5. the forecast (``PDMObservation.update``): the **current** detections (t = 0) within 100 m of the
   ego centre, nearest 50 vehicles / 25 pedestrians / 10 bicycles / 50 static objects, agents moved
   at constant velocity along their (possibly flipped) heading, static objects fixed, red on-route
   lane connectors as obstacles; 26 maps at 0.2 s, indexed by t // 2;
6. the IDM unroll of 3 paths (centerline, −1 m, +1 m) × 5 speed-limit fractions;
7. simulation (:func:`drift.scoring.simulation.simulate_proposals`), scoring, argmax (the first
   maximum), the winner extended to 50 steps. NAVSIM v1.1's metric cache ranks with the v1
   PDMScorer (:func:`drift.scoring.pdm_score.score_proposals_v1`), HEAD's with the v2 one
   (:func:`drift.scoring.pdm_score.score_proposals_v2`, navsim.md §3.14 step 7 and §4.1: "the v2
   reference trajectory is not v1's"). Both are made here from one simulation of the same 15
   proposals (the unroll and the simulator are the same in both versions, navsim.md §4.8): the
   v1-ranked reference serves PDMS, the v2-ranked one EPDMS.

The proposals are scored on **the forecast** (``self._observation`` of the planner, as in
``AbstractPDMClosedPlanner._get_closed_loop_trajectory``), not on the 10 Hz ground-truth observation
that the metric cache stores for scoring agents. NAVSIM's scorer skips red-light tokens in NC and
TTC and starts both ignore lists with the tracks that overlap the ego at t = 0
(``collided_track_ids``); our scorers have no such list, so those tracks and the red lights are
left out of the boxes they are given, which is equivalent. The red lights reach the v2 scorer's
TLC as ``red_lights``, which reads no ignore list (see :func:`scoring_observation`).

Deliberate replications of NAVSIM quirks (each marked ``quirk`` below): the leading agent at step 1
is the zero-initialised row (so the first IDM step brakes with a 1 m gap); one
``leading_agent_array`` buffer is shared by the five proposals of a path, so a velocity or rear
length set for one proposal leaks into the next when the next one does not overwrite it; the
position update uses the previous velocity (explicit Euler).

Assumptions where navsim.md is silent (NAVSIM's code followed; see the comments at each place):
- inputs: the current detections as box dicts (global centres and velocities,
  ``golden_detections``); an :class:`Observation` is accepted as an approximation (see
  :func:`_detections`);
- route ids missing from the map are dropped (NAVSIM would fail on them);
- candidates are taken in index order where NAVSIM takes an STRtree query order (lead obstacle),
  which only matters for exact distance ties; the starting-lane query uses an STRtree with NAVSIM's
  node capacity 10;
- the 15 proposals are scored on the drivable-map polygons that contain at least one ego point
  (exactly the same scores as with the full map, see :func:`_polygons_near`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely
import shapely.ops
from shapely import STRtree
from shapely.geometry import LineString, Point, Polygon

from drift.data.geometry import polyline_headings
from drift.data.map import MapLayers
from drift.scoring.constants import (
    EGO_LENGTH,
    EGO_WIDTH,
    HEADING,
    REAR_AXLE_TO_CENTER,
    STATE_SIZE,
    VX,
    X,
    Y,
)
from drift.scoring.ego import ego_centres, ego_corners
from drift.scoring.metric_cache import MetricCache, Observation, drivable_map
from drift.scoring.pdm_score import score_proposals_v1, score_proposals_v2
from drift.scoring.route_correction import correct_route, dedupe_route
from drift.scoring.simulation import interpolate_states, simulate_proposals

MAP_RADIUS_M = 100.0  # navsim.md §3.14: map_radius (drivable map and forecast objects)
NUM_PROPOSAL_POSES = 40  # navsim.md §3.14: proposal sampling 40 @ 0.1 s
NUM_TRAJECTORY_POSES = 50  # navsim.md §3.14: trajectory sampling extended to 50 @ 0.1 s
INTERVAL_S = 0.1  # navsim.md §3.14: interval_length
INTERVAL_US = int(INTERVAL_S * 1e6)  # nuPlan TimePoint(int(interval * 1e6))
LATERAL_OFFSETS = (-1.0, 1.0)  # navsim.md §3.14: lateral_offsets, positive = left (heading + π/2)
SPEED_LIMIT_FRACTIONS = np.array([0.2, 0.4, 0.6, 0.8, 1.0])  # navsim.md §3.14: BatchIDMPolicy
FALLBACK_TARGET_VELOCITY = 15.0  # navsim.md §3.14: m/s when the lane has no speed limit
MIN_GAP_TO_LEAD_AGENT = 1.0  # navsim.md §3.14: s₀ [m]
HEADWAY_TIME = 1.5  # navsim.md §3.14: T [s]
ACCEL_MAX = 1.5  # navsim.md §3.14: a [m/s²]
DECEL_MAX = 3.0  # navsim.md §3.14: b [m/s²]
ACCELERATION_EXPONENT = 10  # navsim.md §3.14: δ, hard-coded
LEADING_AGENT_UPDATE_RATE = 2  # navsim.md §3.14 step 6: leading obstacle recomputed every 2 steps
OBSERVATION_SAMPLE_RES = 2  # navsim.md §3.14 step 5: forecast every 0.2 s, maps indexed t // 2
# navsim.md §3.14 step 5: PDMObservation._observation_samples = 50 (40 + 10 is not > 50) → 26 maps
OBSERVATION_SAMPLES = max(NUM_PROPOSAL_POSES + int(1 / INTERVAL_S), NUM_TRAJECTORY_POSES)
MAX_DYNAMIC_OBJECTS = {"vehicle": 50, "pedestrian": 25, "bicycle": 10}  # navsim.md §3.14 step 5
MAX_STATIC_OBJECTS = 50  # navsim.md §3.14 step 5
ROUTE_SEARCH_DEPTH = 30  # navsim.md §3.14 step 4: target = last block of [current, current + 30)
PATH_MIN_DISTANCE = 1e-5  # navsim.md §3.14 step 4: PDMPath clips distances to [1e-5, L]
RED_LIGHT_TOKEN = "red_light"  # navsim.md §4.1 / PDMObservation: red-light tokens "red_light_<id>"
# navsim.md §3.14 step 6: corridor buffer 1.1485 m (square caps); rear length 2.588 m with no lead
EGO_HALF_WIDTH_BUFFER = EGO_WIDTH / 2
EGO_HALF_LENGTH_REAR = EGO_LENGTH / 2


# --------------------------------------------------------------------------------------------------
# result
# --------------------------------------------------------------------------------------------------
@dataclass
class PDMClosedResult:
    """PDM-Closed's trajectory and the route / centerline the metric cache stores with it."""

    times_us: np.ndarray  # (51,) int64, t0 + 0.1 s * k
    # (51, 11): x, y, heading of the chosen proposal extended to 5 s; other columns 0 (§3.14 step 7)
    states: np.ndarray  # ranked by the v1 scorer (NAVSIM v1.1's metric cache: PDMS)
    states_v2: np.ndarray  # ranked by the v2 scorer (HEAD's metric cache: EPDMS, navsim.md §4.1)
    # (K, 3) PDMPath states x, y, unwrapped heading (what EP / LK project onto)
    centerline: np.ndarray
    route_lane_ids: list[str]  # lanes and lane connectors of the corrected route
    route_roadblock_ids: list[str]  # corrected route
    # diagnostics: chosen proposal, the 15 scores and sub-metrics, unrolled / simulated proposals
    debug: dict[str, Any] = field(default_factory=dict, repr=False)


# --------------------------------------------------------------------------------------------------
# PDMPath (navsim.md §3.14 step 4, ``utils/pdm_path.py``)
# --------------------------------------------------------------------------------------------------
class PDMPath:
    """A discrete (x, y, heading) path interpolated by arc length.

    Heading is unwrapped (``np.unwrap``) before interpolation and wrapped back with arctan2(sin,
    cos); distances are clipped to [1e-5, L]; NaN results become 0 (all as in NAVSIM). Interpolation
    is scipy ``interp1d`` arithmetic (the progress is already sorted, and scipy's stable mergesort
    keeps duplicated junction vertices in path order).
    """

    def __init__(self, discrete_path: np.ndarray) -> None:
        self.discrete_path = np.asarray(discrete_path, dtype=np.float64)
        states = self.discrete_path.copy()
        states[:, 2] = np.unwrap(states[:, 2], axis=0)
        self.states = states
        # ``calculate_progress``: cumulative norm of the (x, y) differences
        diffs = np.concatenate(([np.diff(states[:, 0])], [np.diff(states[:, 1])]), axis=0)
        self.progress = np.cumsum(np.append(0.0, np.linalg.norm(diffs, axis=0)), dtype=np.float64)
        self.linestring: LineString = shapely.linestrings(states[:, :2])

    @property
    def length(self) -> float:
        return float(self.progress[-1])

    def project(self, points: Any) -> Any:
        return shapely.line_locate_point(self.linestring, points)

    def interpolate(self, distances: np.ndarray) -> np.ndarray:
        """(n,) distances → (n, 3) x, y, wrapped heading."""
        clipped = np.clip(np.asarray(distances, dtype=np.float64), PATH_MIN_DISTANCE, self.length)
        # scipy ``interp1d`` (kind="linear") arithmetic, inlined for speed: searchsorted (left),
        # indices clipped to [1, n − 1], slope·(x − x_lo) + y_lo; a zero-length segment gives NaN
        hi = np.searchsorted(self.progress, clipped).clip(1, len(self.progress) - 1)
        lo = hi - 1
        x_lo, x_hi = self.progress[lo], self.progress[hi]
        y_lo, y_hi = self.states[lo], self.states[hi]
        with np.errstate(divide="ignore", invalid="ignore"):
            slope = (y_hi - y_lo) / (x_hi - x_lo)[:, None]
            out = slope * (clipped - x_lo)[:, None] + y_lo
        out[..., 2] = np.arctan2(np.sin(out[..., 2]), np.cos(out[..., 2]))
        out[np.isnan(out)] = 0.0
        return out

    def substring(self, start: float, end: float) -> LineString:
        """``PDMPath.substring``: the path vertices with progress in [start, end] when there are at
        least two of them, else shapely's ``substring`` (NAVSIM's "faster method first")."""
        start = float(np.clip(start, 0.0, self.length))
        end = float(np.clip(end, 0.0, self.length))
        inside = (start <= self.progress) & (self.progress <= end)
        coordinates = self.states[inside, :2]
        if len(coordinates) > 1:
            return LineString(coordinates)
        return shapely.ops.substring(self.linestring, start, end)


def baseline_path(layers: MapLayers, lane_id: str) -> np.ndarray:
    """A lane's baseline ``discrete_path`` (navsim.md §2): its centerline vertices, heading = atan2
    to the next vertex, the last vertex repeating the previous heading."""
    points = np.asarray(layers.lanes[lane_id].centerline[:, :2], dtype=np.float64)
    return np.column_stack([points, polyline_headings(points)])


def parallel_discrete_path(discrete_path: np.ndarray, offset: float) -> np.ndarray:
    """``parallel_discrete_path``: each state shifted by ``offset`` along heading + π/2 (left)."""
    theta = discrete_path[:, 2] + np.pi / 2
    return np.column_stack(
        [
            discrete_path[:, 0] + np.cos(theta) * offset,
            discrete_path[:, 1] + np.sin(theta) * offset,
            discrete_path[:, 2],
        ]
    )


# --------------------------------------------------------------------------------------------------
# nuPlan geometry helpers
# --------------------------------------------------------------------------------------------------
def _box_coords(
    x: np.ndarray,
    y: np.ndarray,
    heading: np.ndarray,
    half_length: np.ndarray,
    half_width: np.ndarray,
) -> np.ndarray:
    """(N, 5, 2) nuPlan ``OrientedBox.all_corners`` (FL, RL, RR, FR, via
    ``translate_longitudinally_and_laterally``), closed with FL again (PDMObservation's rings)."""
    lon = np.array([1.0, -1.0, -1.0, 1.0, 1.0])[None] * half_length[:, None]
    lat = np.array([1.0, 1.0, -1.0, -1.0, 1.0])[None] * half_width[:, None]
    h = heading[:, None]
    half_pi = np.pi / 2.0
    cx = x[:, None] + (lat * np.cos(h + half_pi)) + (lon * np.cos(h))
    cy = y[:, None] + (lat * np.sin(h + half_pi)) + (lon * np.sin(h))
    return np.stack([cx, cy], axis=-1)


def _ego_footprints(rear_axles: np.ndarray) -> np.ndarray:
    """(n,) nuPlan ``CarFootprint.build_from_rear_axle(...).oriented_box.geometry`` (Pacifica) of
    (n, ≥3) rear-axle poses: centre 1.461 m ahead (``translate_longitudinally``), then the box."""
    x, y, h = rear_axles[:, 0], rear_axles[:, 1], rear_axles[:, 2]
    cx, cy = x + REAR_AXLE_TO_CENTER * np.cos(h), y + REAR_AXLE_TO_CENTER * np.sin(h)
    n = len(rear_axles)
    coords = _box_coords(cx, cy, h, np.full(n, EGO_LENGTH / 2), np.full(n, EGO_WIDTH / 2))
    return shapely.polygons(coords)


def _ego_footprint(rear_axle: np.ndarray) -> Polygon:
    return _ego_footprints(np.asarray(rear_axle, dtype=np.float64)[None, :3])[0]


def _ego_centre(rear_axle: np.ndarray) -> np.ndarray:
    h = float(rear_axle[2])
    return np.array(
        [
            rear_axle[0] + REAR_AXLE_TO_CENTER * np.cos(h),
            rear_axle[1] + REAR_AXLE_TO_CENTER * np.sin(h),
        ]
    )


def _normalize_angle(angle: Any) -> Any:
    return np.arctan2(np.sin(angle), np.cos(angle))


# --------------------------------------------------------------------------------------------------
# route lanes, drivable map, starting lane, centerline (navsim.md §3.14 steps 2–4)
# --------------------------------------------------------------------------------------------------
def route_lane_ids_of(layers: MapLayers, route_roadblock_ids: list[str]) -> list[str]:
    """``_load_route_dicts``: interior lanes / connectors of the route blocks, in route order."""
    lanes: dict[str, None] = {}
    for rb_id in dedupe_route(layers, route_roadblock_ids):
        for lane_id in layers.roadblocks[rb_id].lane_ids:
            if lane_id in layers.lanes:
                lanes[lane_id] = None
    return list(lanes)


@dataclass
class _DrivableMap:
    """``PDMDrivableMap.from_simulation`` (navsim.md §2) with its STRtree (node capacity 10)."""

    ids: list[str]
    types: list[str]
    polygons: list[np.ndarray]
    geometries: np.ndarray
    tree: STRtree

    @classmethod
    def build(cls, layers: MapLayers, ego_state: np.ndarray) -> _DrivableMap:
        ids, types, polygons = drivable_map(layers, _ego_centre(ego_state), MAP_RADIUS_M)
        geometries = np.array([Polygon(p) for p in polygons], dtype=object)
        return cls(ids, types, polygons, geometries, STRtree(geometries, node_capacity=10))


def starting_lane(
    layers: MapLayers, ego_state: np.ndarray, route_lanes: list[str], dmap: _DrivableMap
) -> str:
    """``_get_starting_lane`` (navsim.md §3.14 step 3)."""
    rear = np.asarray(ego_state[:2], dtype=np.float64)
    heading = float(ego_state[HEADING])
    route_set = set(route_lanes)
    candidates, errors = [], []
    # drivable-map polygons meeting the rear-axle point, in STRtree query order; NAVSIM checks the
    # token against the route lanes whatever the polygon's type
    for idx in dmap.tree.query(Point(rear[0], rear[1]), predicate="intersects"):
        token = dmap.ids[int(idx)]
        if token in route_set:
            path = baseline_path(layers, token)
            distances = ((rear[None] - path[:, :2]) ** 2).sum(axis=-1) ** 0.5
            error = abs(float(_normalize_angle(path[int(np.argmin(distances)), 2] - heading)))
            candidates.append(token), errors.append(error)
    if candidates:
        return candidates[int(np.argmin(np.abs(errors)))]
    # fallback: a route lane containing the ego centre, else the closest to the ego footprint
    # (NAVSIM's loop: the first containing lane breaks, otherwise strictly smaller distances win)
    centre = Point(*_ego_centre(ego_state))
    footprint = _ego_footprint(ego_state)
    best, closest = None, np.inf
    for lane_id in route_lanes:
        polygon = Polygon(layers.lanes[lane_id].polygon)
        if polygon.contains(centre):
            best = lane_id
            break
        distance = polygon.distance(footprint)
        if distance < closest:
            best, closest = lane_id, distance
    if best is None:
        raise ValueError("PDM-Closed: the route has no lanes")
    return best


def _lane_length(layers: MapLayers, lane_id: str) -> float:
    """Dijkstra edge cost: the baseline path length (shapely LineString length)."""
    return float(shapely.length(shapely.linestrings(layers.lanes[lane_id].centerline[:, :2])))


def dijkstra_lanes(
    layers: MapLayers, start: str, candidates: list[str], target_roadblock: str
) -> tuple[list[str], bool]:
    """NAVSIM ``Dijkstra.search`` over lanes (edge cost = baseline length of the entered lane; the
    start costs 1). Goal: a lane of ``target_roadblock``. If not reached, the deepest expanded lane
    with the smallest cost. Ties on the cost go to the earliest queue entry, as in NAVSIM's
    list-based queue."""
    candidate_set = set(candidates)
    parent: dict[str, str | None] = {start: None}
    queue, dist, depth = [start], [1.0], [1]
    expanded, expanded_dist, expanded_depth = [], [], []
    expanded_set: set[str] = set()
    end, found = start, False
    while queue:
        d, idx = min((val, i) for i, val in enumerate(dist))
        current, current_depth = queue[idx], depth[idx]
        del dist[idx], queue[idx], depth[idx]
        if layers.lanes[current].roadblock_id == target_roadblock:
            end, found = current, True
            break
        expanded.append(current), expanded_dist.append(d), expanded_depth.append(current_depth)
        expanded_set.add(current)
        for nxt in layers.lanes[current].outgoing:
            if nxt not in candidate_set or nxt not in layers.lanes:
                continue
            alt = d + _lane_length(layers, nxt)
            if nxt not in expanded_set and nxt not in queue:
                parent[nxt] = current
                queue.append(nxt), dist.append(alt), depth.append(current_depth + 1)
                end = nxt
            elif nxt in queue:
                k = queue.index(nxt)
                if alt < dist[k]:
                    parent[nxt] = current
                    dist[k], depth[k] = alt, current_depth + 1
    if not found:
        deepest = max(expanded_depth)
        at_depth = [i for i, dd in enumerate(expanded_depth) if dd == deepest]
        _, k = min((expanded_dist[i], j) for j, i in enumerate(at_depth))
        end = expanded[at_depth[k]]
    path = [end]
    while parent[path[-1]] is not None:
        path.append(parent[path[-1]])  # type: ignore[arg-type]
    path.reverse()
    return path, found


def _discrete_centerline(
    layers: MapLayers, route_ids: list[str], route_lanes: list[str], start: str
) -> tuple[np.ndarray, list[str]]:
    """``_get_discrete_centerline``: Dijkstra toward the last roadblock of the 30-block window from
    the starting lane's roadblock (index 0 if it is not on the route, as np.argmax of all-False
    gives)."""
    start_idx = int(np.argmax(np.array(route_ids) == layers.lanes[start].roadblock_id))
    window = route_ids[start_idx : start_idx + ROUTE_SEARCH_DEPTH]
    lanes, _ = dijkstra_lanes(layers, start, route_lanes, window[-1])
    return np.concatenate([baseline_path(layers, lane_id) for lane_id in lanes], axis=0), lanes


def route_centerline(
    layers: MapLayers, ego_state: np.ndarray, route_roadblock_ids: list[str]
) -> np.ndarray:
    """(K, 3) PDMPath states (x, y, unwrapped heading) of the PDM-Closed centerline (navsim.md §3.14
    steps 3–4) for an already corrected route (see :func:`correct_route`)."""
    route_ids = dedupe_route(layers, route_roadblock_ids)
    route_lanes = route_lane_ids_of(layers, route_ids)
    dmap = _DrivableMap.build(layers, np.asarray(ego_state, dtype=np.float64))
    start = starting_lane(layers, ego_state, route_lanes, dmap)
    discrete, _ = _discrete_centerline(layers, route_ids, route_lanes, start)
    return PDMPath(discrete).states


# --------------------------------------------------------------------------------------------------
# forecast (navsim.md §3.14 step 5, ``PDMObservation.update`` + ``PDMObjectManager``)
# --------------------------------------------------------------------------------------------------
@dataclass
class _Forecast:
    tokens: list[str]  # static (nearest first), vehicles, pedestrians, bicycles, red lights
    types: list[str]
    is_agent: np.ndarray  # (N,) bool; False for static objects and red lights
    is_red: np.ndarray  # (N,) bool
    heading: np.ndarray  # (N,) box heading as detected (not flipped)
    speed: np.ndarray  # (N,) velocity magnitude (0 for static objects and red lights)
    maps: list[np.ndarray]  # 26 × (N,) shapely polygons
    box_coords: np.ndarray  # (26, B, 5, 2) rings of the B = N − red boxes
    collided: np.ndarray  # (N,) bool, ``collided_track_ids``
    red_rings: list[np.ndarray] = field(default_factory=list)  # (P_i, 2) of each red light

    def __getitem__(self, time_idx: int) -> np.ndarray:
        return self.maps[time_idx // OBSERVATION_SAMPLE_RES]


def _detections(observation: Observation | Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The current tracked objects as dicts {token, type, x, y, heading, length, width, vx, vy}.

    A list of box dicts (the 2 Hz frame at t = 0, global box centres and velocities) is what NAVSIM
    uses (``scenario.initial_tracked_objects``). An :class:`Observation` is accepted as an
    approximation: its step 0 boxes with the first-seen speed along the first-seen heading. It
    cannot tell a backward-moving agent (no velocity direction) and it holds tracks seen in a single
    later 2 Hz frame at t = 0 too.
    """
    if not isinstance(observation, Observation):
        return [dict(b) for b in observation]
    ids, corners = observation.steps[0]
    out = []
    for track, c in zip(ids, corners, strict=True):
        i = int(track)
        centre = c.mean(axis=0)
        # box_corners order: front-left, front-right, rear-right, rear-left
        length = float(np.linalg.norm(c[0] - c[3]))
        width = float(np.linalg.norm(c[0] - c[1]))
        h, v = float(observation.first_heading[i]), float(observation.first_speed[i])
        out.append(
            dict(
                token=observation.tokens[i],
                type=observation.types[i],
                x=centre[0],
                y=centre[1],
                heading=h,
                length=length,
                width=width,
                vx=v * np.cos(h),
                vy=v * np.sin(h),
            )
        )
    return out


def build_forecast(
    layers: MapLayers,
    ego_state: np.ndarray,
    detections: list[dict[str, Any]],
    red_connectors: Sequence[str],
    route_lanes: list[str],
) -> _Forecast:
    centre = _ego_centre(ego_state)
    # PDMObjectManager.add_object for objects within 100 m (hypot) of the ego centre
    groups: dict[str, list[dict[str, Any]]] = {k: [] for k in MAX_DYNAMIC_OBJECTS}
    static: list[dict[str, Any]] = []
    for det in detections:
        if det["type"] == "ego":
            continue
        if float(np.hypot(centre[0] - det["x"], centre[1] - det["y"])) > MAP_RADIUS_M:
            continue
        (groups[det["type"]] if det["type"] in groups else static).append(det)

    def nearest(objs: list[dict[str, Any]], cap: int) -> list[dict[str, Any]]:
        if not objs:
            return []
        xy = np.array([[o["x"], o["y"]] for o in objs], dtype=np.float64)
        d = ((xy - centre[None]) ** 2.0).sum(axis=-1) ** 0.5
        return [objs[i] for i in np.argsort(d)][:cap]  # numpy default argsort, as NAVSIM

    boxes = nearest(static, MAX_STATIC_OBJECTS)
    num_static = len(boxes)
    for kind, cap in MAX_DYNAMIC_OBJECTS.items():
        boxes += nearest(groups[kind], cap)
    num_boxes = len(boxes)

    tokens = [str(b["token"]) for b in boxes]
    types = [str(b["type"]) for b in boxes]
    x = np.array([b["x"] for b in boxes], dtype=np.float64)
    y = np.array([b["y"] for b in boxes], dtype=np.float64)
    heading = np.array([b["heading"] for b in boxes], dtype=np.float64)
    half_l = np.array([b["length"] for b in boxes], dtype=np.float64) / 2.0
    half_w = np.array([b["width"] for b in boxes], dtype=np.float64) / 2.0
    vx = np.array([b.get("vx") or 0.0 for b in boxes], dtype=np.float64)
    vy = np.array([b.get("vy") or 0.0 for b in boxes], dtype=np.float64)
    is_agent = np.arange(num_boxes) >= num_static
    speed = np.where(is_agent, np.hypot(vx, vy), 0.0)  # StateVector2D.magnitude
    # an agent drives forward when its heading is within ±90° of its velocity direction; otherwise
    # it is moved along heading + π (its box is not rotated)
    forward = np.abs(_normalize_angle(heading - np.arctan2(vy, vx))) < np.pi / 2
    track_heading = np.where(forward, heading, _normalize_angle(heading + np.pi))
    dxy = np.stack([np.cos(track_heading) * speed, np.sin(track_heading) * speed], axis=-1)
    dxy[~is_agent] = 0.0
    coords0 = _box_coords(x, y, heading, half_l, half_w) if num_boxes else np.zeros((0, 5, 2))

    # red lights: the polygon of every on-route lane connector whose status is RED
    route_set = set(route_lanes)
    red_ids = [str(c) for c in red_connectors if str(c) in route_set]
    red_polygons = [Polygon(layers.lanes[c].polygon) for c in red_ids]
    tokens += [f"{RED_LIGHT_TOKEN}_{c}" for c in red_ids]
    types += ["red_light"] * len(red_ids)
    n = len(tokens)

    samples = np.arange(0, OBSERVATION_SAMPLES + OBSERVATION_SAMPLE_RES, OBSERVATION_SAMPLE_RES)
    maps, box_coords = [], np.zeros((len(samples), num_boxes, 5, 2))
    red_array = np.empty(len(red_polygons), dtype=object)
    red_array[:] = red_polygons
    for k, sample in enumerate(samples):
        delta_t = float(sample) * INTERVAL_S
        coords_t = coords0 + delta_t * dxy[:, None]  # static objects have dxy = 0
        box_coords[k] = coords_t
        polys = shapely.polygons(coords_t) if num_boxes else np.zeros(0, dtype=object)
        maps.append(np.concatenate([polys, red_array]))

    # objects meeting the ego footprint at t = 0 are ignored from then on (a red light only when the
    # ego lies within it)
    ego = _ego_footprint(ego_state)
    collided = np.zeros(n, dtype=bool)
    if n:
        hits = shapely.intersects(ego, maps[0])
        within = np.array([ego.within(p) for p in maps[0][num_boxes:]], dtype=bool)
        collided[:num_boxes] = hits[:num_boxes]
        collided[num_boxes:] = hits[num_boxes:] & within
    is_red = np.arange(n) >= num_boxes
    return _Forecast(
        tokens=tokens,
        types=types,
        is_agent=np.concatenate([is_agent, np.zeros(len(red_ids), dtype=bool)]),
        is_red=is_red,
        heading=np.concatenate([heading, np.zeros(len(red_ids))]),
        speed=np.concatenate([speed, np.zeros(len(red_ids))]),
        maps=maps,
        box_coords=box_coords,
        collided=collided,
        red_rings=[np.asarray(layers.lanes[c].polygon, dtype=np.float64) for c in red_ids],
    )


def scoring_observation(
    forecast: _Forecast, num_steps: int = OBSERVATION_SAMPLES + OBSERVATION_SAMPLE_RES
) -> Observation:
    """The forecast as the Observation our scorers read: ``num_steps`` (52) 10 Hz steps, step t
    being map t // 2; red lights and the tracks overlapping the ego at t = 0 are left out of the
    boxes (NAVSIM's scorer skips red-light tokens in NC / TTC and starts both ignore lists with
    ``collided_track_ids``). The red lights are the v2 scorer's ``red_lights`` at every step, the
    ones the ego starts in included: TLC reads every red-light token of ``observation[t]`` and no
    ignore list (navsim.md §4.1); the v1 scorer does not read them."""
    keep = np.flatnonzero(~forecast.is_red & ~forecast.collided)
    tokens = [forecast.tokens[i] for i in keep]
    ids = np.arange(len(keep), dtype=np.int64)
    per_map = [(ids, forecast.box_coords[m][keep, :4]) for m in range(len(forecast.maps))]
    red_tokens = [t for t, red in zip(forecast.tokens, forecast.is_red, strict=True) if red]
    return Observation(
        tokens=tokens,
        types=[forecast.types[i] for i in keep],
        is_agent=forecast.is_agent[keep].copy(),
        first_heading=forecast.heading[keep].copy(),
        first_speed=forecast.speed[keep].copy(),
        steps=[per_map[t // OBSERVATION_SAMPLE_RES] for t in range(num_steps)],
        red_lights=[(list(red_tokens), list(forecast.red_rings)) for _ in range(num_steps)],
    )


# --------------------------------------------------------------------------------------------------
# proposals: IDM unroll along 3 paths (navsim.md §3.14 step 6, PDMGenerator + BatchIDMPolicy)
# --------------------------------------------------------------------------------------------------
class _Generator:
    """``PDMGenerator``: 3 paths × 5 policies, proposal index = lateral · 5 + longitudinal."""

    def __init__(
        self, paths: list[PDMPath], forecast: _Forecast, ego_state: np.ndarray, speed_limit: float
    ) -> None:
        self.paths = paths
        self.forecast = forecast
        self.ego_state = ego_state
        limit = speed_limit if np.isfinite(speed_limit) else FALLBACK_TARGET_VELOCITY
        self.target_velocities = SPEED_LIMIT_FRACTIONS * limit  # BatchIDMPolicy.update
        self.num_lon = len(SPEED_LIMIT_FRACTIONS)
        n = len(paths) * self.num_lon
        self.state = np.zeros((n, NUM_TRAJECTORY_POSES + 1, 3))  # x, y, heading
        self.idm = np.zeros((n, NUM_TRAJECTORY_POSES + 1, 2))  # progress, velocity
        self.lead = np.zeros((n, NUM_TRAJECTORY_POSES + 1, 3))  # progress, velocity, rear length
        self.corridors: dict[int, Any] = {}
        self.not_collided = ~forecast.collided

    def batch(self, lateral: int) -> list[int]:
        return list(range(lateral * self.num_lon, (lateral + 1) * self.num_lon))

    def generate_proposals(self) -> np.ndarray:
        rear = Point(float(self.ego_state[X]), float(self.ego_state[Y]))
        for lateral, path in enumerate(self.paths):
            idcs = self.batch(lateral)
            progress = float(path.project(rear))
            self.idm[idcs, 0, 0] = progress
            self.idm[idcs, 0, 1] = self.ego_state[VX]
            self.state[idcs, 0] = path.interpolate(np.array([progress]))[0]
            for t in range(1, NUM_PROPOSAL_POSES + 1):
                self.step(lateral, idcs, t)
        return self.state

    def extend(self, proposal: int) -> np.ndarray:
        lateral = proposal // self.num_lon
        for t in range(NUM_PROPOSAL_POSES + 1, NUM_TRAJECTORY_POSES + 1):
            self.step(lateral, [proposal], t)
        return self.state[proposal]

    def step(self, lateral: int, idcs: list[int], t: int) -> None:
        self._update_leading_agents(lateral, idcs, t)
        self._update_idm(idcs, t)
        self.state[idcs, t] = self.paths[lateral].interpolate(self.idm[idcs, t, 0])

    def _corridor(self, lateral: int, proposal: int) -> Any:
        if lateral not in self.corridors:
            ego_distance = self.idm[proposal, 0, 0]
            trajectory_distance = (
                ego_distance
                + abs(float(np.max(self.target_velocities))) * NUM_TRAJECTORY_POSES * INTERVAL_S
            )
            ahead = self.paths[lateral].substring(ego_distance, trajectory_distance)
            self.corridors[lateral] = ahead.buffer(EGO_HALF_WIDTH_BUFFER, cap_style="square")
        return self.corridors[lateral]

    def _update_leading_agents(self, lateral: int, idcs: list[int], t: int) -> None:
        if t % LEADING_AGENT_UPDATE_RATE != 0:
            # quirk: at t = 1 this copies the zero row of t = 0 (lead at progress 0, 1 m gap)
            self.lead[idcs, t] = self.lead[idcs, t - 1]
            return
        path = self.paths[lateral]
        geometries = self.forecast[t]
        corridor = self._corridor(lateral, idcs[0])
        # objects meeting the corridor, minus collided ones (index order stands in for the STRtree
        # order; it matters only for exact distance ties)
        hit = np.flatnonzero(shapely.intersects(corridor, geometries) & self.not_collided)
        progress = path.project(shapely.centroid(geometries[hit])) if len(hit) else np.zeros(0)
        if len(hit):  # footprint-to-object distances of every proposal of the batch at once
            footprints = _ego_footprints(self.state[idcs, t - 1])
            all_distances = shapely.distance(footprints[:, None], geometries[hit][None, :])
        buffer = np.zeros(3)  # quirk: one buffer shared by the proposals of this path
        for j, p in enumerate(idcs):
            ego_progress = self.idm[p, t - 1, 0]
            is_ahead = progress > ego_progress
            ahead = hit[is_ahead]
            if len(ahead):
                distances = all_distances[j, is_ahead]
                k = int(np.argmin(distances))
                buffer[0] = ego_progress + distances[k]
                nearest = int(ahead[k])
                if not self.forecast.is_red[nearest]:
                    buffer[1] = self._lead_velocity(self.state[p, t - 1, 2], nearest)
            else:  # free driving
                buffer[0] = float(path.linestring.length)
                buffer[2] = EGO_HALF_LENGTH_REAR
            self.lead[p, t] = buffer

    def _lead_velocity(self, ego_heading: float, obj: int) -> float:
        """Agent speed projected on the ego heading (detected heading, not flipped); 0 if static."""
        if not self.forecast.is_agent[obj]:
            return 0.0
        relative = float(_normalize_angle(self.forecast.heading[obj] - ego_heading))
        return float(np.cos(relative) * self.forecast.speed[obj])

    def _update_idm(self, idcs: list[int], t: int) -> None:
        """``BatchIDMPolicy.propagate`` for one 0.1 s step (explicit Euler, v not clamped at 0)."""
        previous, lead = self.idm[idcs, t - 1], self.lead[idcs, t]
        x_agent, v_agent = previous[:, 0], previous[:, 1]
        x_lead, v_lead, l_r_lead = lead[:, 0], lead[:, 1], lead[:, 2]
        target = self.target_velocities[[p % self.num_lon for p in idcs]]
        s_star = (
            MIN_GAP_TO_LEAD_AGENT
            + v_agent * HEADWAY_TIME
            + (v_agent * (v_agent - v_lead)) / (2 * np.sqrt(ACCEL_MAX * DECEL_MAX))
        )
        s_alpha = np.maximum(x_lead - x_agent - l_r_lead, MIN_GAP_TO_LEAD_AGENT)
        with np.errstate(divide="ignore", invalid="ignore"):
            v_dot = ACCEL_MAX * (
                1 - (v_agent / target) ** ACCELERATION_EXPONENT - (s_star / s_alpha) ** 2
            )
        v_dot = np.clip(v_dot, -DECEL_MAX, ACCEL_MAX)
        self.idm[idcs, t, 0] = x_agent + INTERVAL_S * v_agent
        self.idm[idcs, t, 1] = v_agent + INTERVAL_S * v_dot


# --------------------------------------------------------------------------------------------------
# PDM-Closed
# --------------------------------------------------------------------------------------------------
def _polygons_near(dmap: _DrivableMap, simulated: np.ndarray) -> np.ndarray:
    """Indices (in map order) of the drivable-map polygons that strictly contain at least one ego
    corner, centre or rear axle of the simulated proposals.

    The v1 metrics read the drivable map only through strict point-in-polygon tests
    (``contains_xy``) of exactly those points (ego areas; rear axle in an intersection), so a
    polygon containing none of them never changes a flag: scoring on this subset gives the scores of
    the full 100 m map, faster.
    """
    points = np.concatenate(
        [
            ego_corners(simulated).reshape(-1, 2),
            ego_centres(simulated).reshape(-1, 2),
            simulated[..., [X, Y]].reshape(-1, 2),
        ]
    )
    keep = [
        i
        for i, polygon in enumerate(dmap.geometries)
        if shapely.contains_xy(polygon, points[:, 0], points[:, 1]).any()
    ]
    return np.asarray(keep, dtype=np.int64)


def pdm_closed(
    layers: MapLayers,
    ego_state: np.ndarray,
    time_us: int,
    route_roadblock_ids: list[str],
    observation: Observation | Sequence[Mapping[str, Any]],
    red_connectors: Sequence[str],
) -> PDMClosedResult:
    """Full PDM-Closed (navsim.md §3.14) for one scene.

    ``ego_state`` is the (11,) rear-axle state at ``time_us``; ``route_roadblock_ids`` the route
    before correction; ``observation`` the current tracked objects: preferably the t = 0 boxes as
    dicts {token, type, x, y, heading, length, width, vx, vy} (global box centres and velocities,
    e.g. :func:`golden_detections`), else an :class:`Observation` whose step 0 is used (see
    :func:`_detections`); ``red_connectors`` the ids of the lane connectors whose light is red.
    """
    ego_state = np.asarray(ego_state, dtype=np.float64)
    # 1. route correction (on the first iteration, with the rear-axle pose)
    # (the planner reloads its route dicts from the corrected ids, dropping repeats)
    route_ids = dedupe_route(layers, correct_route(layers, ego_state, route_roadblock_ids))
    route_lanes = route_lane_ids_of(layers, route_ids)
    # 2. drivable map around the ego centre
    dmap = _DrivableMap.build(layers, ego_state)
    # 5. forecast (NAVSIM updates the observation before the proposal paths)
    forecast = build_forecast(
        layers, ego_state, _detections(observation), red_connectors, route_lanes
    )
    # 3.–4. starting lane, centerline and the two lateral offsets
    start = starting_lane(layers, ego_state, route_lanes, dmap)
    discrete, centerline_lanes = _discrete_centerline(layers, route_ids, route_lanes, start)
    centerline = PDMPath(discrete)
    paths = [centerline] + [PDMPath(parallel_discrete_path(discrete, o)) for o in LATERAL_OFFSETS]
    # 6. IDM unroll of the 15 proposals (target velocity from the starting lane's speed limit)
    generator = _Generator(paths, forecast, ego_state, float(layers.lanes[start].speed_limit_mps))
    proposals = generator.generate_proposals()
    # 7. simulate, score on the forecast, choose, extend
    references = np.zeros((len(proposals), NUM_PROPOSAL_POSES + 1, STATE_SIZE))
    references[..., :3] = proposals[:, : NUM_PROPOSAL_POSES + 1]
    simulated = simulate_proposals(references, ego_state)
    times_us = int(time_us) + INTERVAL_US * np.arange(NUM_TRAJECTORY_POSES + 1, dtype=np.int64)
    near = _polygons_near(dmap, simulated)
    cache = MetricCache(
        token="",
        time_us=int(time_us),
        ego_state=ego_state,
        observation=scoring_observation(forecast),
        map_ids=[dmap.ids[i] for i in near],
        map_types=[dmap.types[i] for i in near],
        map_polygons=[dmap.polygons[i] for i in near],
        route_lane_ids=route_lanes,
        centerline=centerline.states,
        pdm_times_us=times_us,
        pdm_states=np.zeros((len(times_us), STATE_SIZE)),
    )
    # simulate once, rank twice (navsim.md §3.14 step 7): np.argmax takes the first maximum, so
    # a tie (e.g. TLC 0 for every proposal when the ego starts on a red connector) goes to 0
    metrics = score_proposals_v1(cache, simulated)
    metrics_v2 = score_proposals_v2(cache, simulated, v1=metrics)  # reuses v1's areas, NC, TTC
    chosen = int(np.argmax(metrics["score"]))
    chosen_v2 = int(np.argmax(metrics_v2["score"]))
    raw = _extended(generator, chosen)
    raw_v2 = raw if chosen_v2 == chosen else _extended(generator, chosen_v2)
    # the stored InterpolatedTrajectory sampled at its own 0.1 s time points
    states = interpolate_states(times_us, raw, times_us)
    states_v2 = states if chosen_v2 == chosen else interpolate_states(times_us, raw_v2, times_us)
    return PDMClosedResult(
        times_us=times_us,
        states=states,
        states_v2=states_v2,
        centerline=centerline.states,
        route_lane_ids=route_lanes,
        route_roadblock_ids=route_ids,
        debug={
            "chosen": chosen,
            "chosen_v2": chosen_v2,
            "starting_lane": start,
            "centerline_lanes": centerline_lanes,
            "scores": np.asarray(metrics["score"]),
            "scores_v2": np.asarray(metrics_v2["score"]),
            "metrics": metrics,
            "metrics_v2": metrics_v2,
            "proposals": proposals.copy(),
            "simulated": simulated,
            "leading": generator.lead.copy(),
            "idm": generator.idm.copy(),
            "forecast_tokens": forecast.tokens,
            "collided": [t for t, c in zip(forecast.tokens, forecast.collided, strict=True) if c],
            "raw_states": raw,
            "raw_states_v2": raw_v2,
            "scoring_cache": cache,
        },
    )


def _extended(generator: _Generator, proposal: int) -> np.ndarray:
    """(51, 11) the proposal extended to 50 steps with its IDM (x, y, heading; rest 0). Extending
    one proposal reads and writes only its own rows, so a second one can follow."""
    raw = np.zeros((NUM_TRAJECTORY_POSES + 1, STATE_SIZE))
    raw[:, :3] = generator.extend(proposal)
    return raw


# --------------------------------------------------------------------------------------------------
# golden-file helpers
# --------------------------------------------------------------------------------------------------
def golden_detections(scene: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The current tracked objects of a golden scene: its ``agents_global_2hz`` frame at t = 0."""
    frame = next(f for f in scene["agents_global_2hz"] if abs(float(f["t"])) < 1e-9)
    return [dict(a) for a in frame["agents"]]


def golden_red_connectors(scene: Mapping[str, Any]) -> list[str]:
    """Lane connectors whose light is red in a golden scene (``traffic_lights``: [id, is_red])."""
    return [str(c) for c, red in scene.get("traffic_lights", []) if red]


__all__ = [
    "PDMClosedResult",
    "PDMPath",
    "baseline_path",
    "build_forecast",
    "correct_route",
    "dijkstra_lanes",
    "golden_detections",
    "golden_red_connectors",
    "pdm_closed",
    "route_centerline",
    "route_lane_ids_of",
    "scoring_observation",
    "starting_lane",
]
