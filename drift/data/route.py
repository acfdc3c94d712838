"""Route centerline and driving command on any MapLayers (navsim.md §1.2 and §3.14 step 4).

The centerline is a Dijkstra search over the route's lanes and lane connectors (edge cost =
baseline length) from the ego's starting lane toward the last route roadblock within the next
30 roadblocks; if that target is not reached, the deepest expanded lane with the smallest cost
wins, as in NAVSIM's PDM-Closed. The driving command follows OpenScene's definition: the pose
20 m further along the centerline, expressed in the frame of the current centerline pose;
lateral ≥ 2 m → left, ≤ −2 m → right, otherwise straight.
"""

from __future__ import annotations

import heapq

import numpy as np
from shapely.geometry import LineString, Point, Polygon

from drift.data.geometry import (
    global_to_local,
    polyline_arc_length,
    polyline_headings,
    wrap_angle,
)
from drift.data.map import MapLayers

ROUTE_WINDOW = 30  # navsim.md §3.14 step 4: target is the last roadblock in [current, current + 30)
COMMAND_LOOKAHEAD_M = 20.0  # navsim.md §1.2: pose 20 m further along the centerline
COMMAND_LATERAL_M = 2.0  # navsim.md §1.2: y ≥ +2 m left, y ≤ −2 m right


def route_centerline(
    layers: MapLayers, start_lane: str, route_roadblock_ids: list[str], route_lane_ids: list[str]
) -> np.ndarray:
    """(P, 3) global (x, y, heading) centerline from ``start_lane`` along the route."""
    on_route = set(route_lane_ids) | {start_lane}
    block_index = {rb: i for i, rb in enumerate(route_roadblock_ids)}
    start_block = block_index.get(layers.lanes[start_lane].roadblock_id, 0)
    window_end = min(start_block + ROUTE_WINDOW, len(route_roadblock_ids)) - 1
    target_block = route_roadblock_ids[window_end] if route_roadblock_ids else ""

    costs = {start_lane: 0.0}
    parent: dict[str, str] = {}
    heap = [(0.0, start_lane)]
    best_end, best_key = (
        start_lane,
        (block_index.get(layers.lanes[start_lane].roadblock_id, -1), 0.0),
    )
    while heap:
        cost, lane_id = heapq.heappop(heap)
        if cost > costs.get(lane_id, np.inf):
            continue
        lane = layers.lanes[lane_id]
        depth = block_index.get(lane.roadblock_id, -1)
        if (depth, -cost) > (best_key[0], -best_key[1]):
            best_end, best_key = lane_id, (depth, cost)
        if lane.roadblock_id == target_block:
            best_end = lane_id
            break
        for nxt in lane.outgoing:
            if nxt not in on_route or nxt not in layers.lanes:
                continue
            step = float(polyline_arc_length(layers.lanes[nxt].centerline)[-1])
            if cost + step < costs.get(nxt, np.inf):
                costs[nxt] = cost + step
                parent[nxt] = lane_id
                heapq.heappush(heap, (cost + step, nxt))

    path = [best_end]
    while path[-1] in parent:
        path.append(parent[path[-1]])
    path.reverse()
    pieces = []
    for lane_id in path:
        line = layers.lanes[lane_id].centerline
        if pieces and np.linalg.norm(pieces[-1][-1] - line[0]) < 1e-6:
            line = line[1:]
        pieces.append(line)
    points = np.concatenate(pieces)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-6])
    points = points[keep]
    return np.column_stack([points, polyline_headings(points)])


def starting_lane(layers: MapLayers, pose: np.ndarray, hint: str, route_lane_ids: list[str]) -> str:
    """The lane under the rear axle (navsim.md §3.14 step 3): among the route lanes containing
    the rear-axle point, the smallest heading error to the nearest baseline point wins.

    ``hint`` is the source's own lane of the vehicle (SUMO tracks the front bumper, so the rear
    axle may still be on a predecessor); candidates are the hint, its predecessors and the
    other lanes of its roadblock, which keeps the search local and fast.
    """
    lane = layers.lanes[hint]
    candidates = [hint, *lane.incoming, *layers.roadblocks[lane.roadblock_id].lane_ids]
    on_route = set(route_lane_ids)
    point = Point(pose[:2])
    best, best_error = hint, np.inf
    for lane_id in dict.fromkeys(candidates):
        if lane_id not in layers.lanes or (on_route and lane_id not in on_route):
            continue
        candidate = layers.lanes[lane_id]
        if not Polygon(candidate.polygon).contains(point):
            continue
        line = candidate.centerline
        k = int(np.argmin(np.linalg.norm(line - pose[:2], axis=1)))
        headings = polyline_headings(line)
        error = abs(float(wrap_angle(headings[k] - pose[2])))
        if error < best_error:
            best, best_error = lane_id, error
    return best


def pose_along(centerline: np.ndarray, distance: float) -> np.ndarray:
    """(3,) pose at arc length ``distance`` (clamped to the ends), heading of that segment."""
    s = polyline_arc_length(centerline)
    distance = float(np.clip(distance, 0.0, s[-1]))
    k = int(np.clip(np.searchsorted(s, distance, side="right"), 1, len(s) - 1))
    t = (distance - s[k - 1]) / max(s[k] - s[k - 1], 1e-9)
    xy = centerline[k - 1, :2] + t * (centerline[k, :2] - centerline[k - 1, :2])
    heading = np.arctan2(*(centerline[k, 1::-1] - centerline[k - 1, 1::-1]))
    return np.array([xy[0], xy[1], heading])


def driving_command(centerline: np.ndarray, ego_pose: np.ndarray) -> int:
    """Command index (0 left, 1 straight, 2 right; 3 unknown for a degenerate route)."""
    if len(centerline) < 2:
        return 3
    line = LineString(centerline[:, :2])
    progress = line.project(Point(ego_pose[:2]))
    here = pose_along(centerline, progress)
    ahead = pose_along(centerline, progress + COMMAND_LOOKAHEAD_M)
    lateral = global_to_local(ahead[None], here)[0, 1]
    if lateral >= COMMAND_LATERAL_M:
        return 0
    if lateral <= -COMMAND_LATERAL_M:
        return 2
    return 1
