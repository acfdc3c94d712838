"""PDM-Closed's paths and route (navsim.md §3.14 steps 2–4; NAVSIM v1.1 pdm_planner utils).

``PDMPath`` (a discrete path with linear interpolation along its arc length), the nuPlan box and
ego-footprint helpers, and what :func:`drift.scoring.reference.pdm_closed.pdm_closed` needs of the
map: the route lanes, the drivable map around the ego, the starting lane and the Dijkstra
centerline over the route lanes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely
import shapely.ops
from shapely import STRtree
from shapely.geometry import LineString, Point, Polygon

from drift.data.geometry import box_corners, polyline_headings, wrap_angle
from drift.data.map import MapLayers
from drift.scoring.constants import EGO_LENGTH, EGO_WIDTH, HEADING, REAR_AXLE_TO_CENTER
from drift.scoring.metric_cache import drivable_map
from drift.scoring.reference.route_correction import dedupe_route

MAP_RADIUS_M = 100.0  # navsim.md §3.14: map_radius (drivable map and forecast objects)
ROUTE_SEARCH_DEPTH = 30  # navsim.md §3.14 step 4: target = last block of [current, current + 30)
PATH_MIN_DISTANCE = 1e-5  # navsim.md §3.14 step 4: PDMPath clips distances to [1e-5, L]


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
        out[..., 2] = wrap_angle(out[..., 2])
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
def box_rings(boxes: np.ndarray) -> np.ndarray:
    """(N, 5, 2) rings of (N, 5) boxes (x, y, heading, length, width): nuPlan
    ``OrientedBox.all_corners`` (FL, RL, RR, FR, :func:`drift.data.geometry.box_corners`), closed
    with FL again (PDMObservation's rings)."""
    corners = box_corners(boxes)
    return np.concatenate([corners, corners[:, :1]], axis=1)


def ego_footprints(rear_axles: np.ndarray) -> np.ndarray:
    """(n,) nuPlan ``CarFootprint.build_from_rear_axle(...).oriented_box.geometry`` (Pacifica) of
    (n, ≥3) rear-axle poses: centre 1.461 m ahead (``translate_longitudinally``), then the box."""
    x, y, h = rear_axles[:, 0], rear_axles[:, 1], rear_axles[:, 2]
    cx, cy = x + REAR_AXLE_TO_CENTER * np.cos(h), y + REAR_AXLE_TO_CENTER * np.sin(h)
    n = len(rear_axles)
    boxes = np.stack([cx, cy, h, np.full(n, EGO_LENGTH), np.full(n, EGO_WIDTH)], axis=-1)
    return shapely.polygons(box_rings(boxes))


def ego_footprint(rear_axle: np.ndarray) -> Polygon:
    return ego_footprints(np.asarray(rear_axle, dtype=np.float64)[None, :3])[0]


def ego_centre(rear_axle: np.ndarray) -> np.ndarray:
    h = float(rear_axle[2])
    return np.array(
        [
            rear_axle[0] + REAR_AXLE_TO_CENTER * np.cos(h),
            rear_axle[1] + REAR_AXLE_TO_CENTER * np.sin(h),
        ]
    )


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
class DrivableMap:
    """``PDMDrivableMap.from_simulation`` (navsim.md §2) with its STRtree (node capacity 10)."""

    ids: list[str]
    types: list[str]
    polygons: list[np.ndarray]
    geometries: np.ndarray
    tree: STRtree

    @classmethod
    def build(cls, layers: MapLayers, ego_state: np.ndarray) -> DrivableMap:
        ids, types, polygons = drivable_map(layers, ego_centre(ego_state), MAP_RADIUS_M)
        geometries = np.array([Polygon(p) for p in polygons], dtype=object)
        return cls(ids, types, polygons, geometries, STRtree(geometries, node_capacity=10))


def starting_lane(
    layers: MapLayers, ego_state: np.ndarray, route_lanes: list[str], dmap: DrivableMap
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
            error = abs(float(wrap_angle(path[int(np.argmin(distances)), 2] - heading)))
            candidates.append(token), errors.append(error)
    if candidates:
        return candidates[int(np.argmin(np.abs(errors)))]
    # fallback: a route lane containing the ego centre, else the closest to the ego footprint
    # (NAVSIM's loop: the first containing lane breaks, otherwise strictly smaller distances win)
    centre = Point(*ego_centre(ego_state))
    footprint = ego_footprint(ego_state)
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


def discrete_centerline(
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
    dmap = DrivableMap.build(layers, np.asarray(ego_state, dtype=np.float64))
    start = starting_lane(layers, ego_state, route_lanes, dmap)
    discrete, _ = discrete_centerline(layers, route_ids, route_lanes, start)
    return PDMPath(discrete).states
