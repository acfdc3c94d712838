"""PDM-Closed route correction on MapLayers (navsim.md §3.14 step 1; NAVSIM route_utils.py).

A re-implementation of ``route_roadblock_correction`` and its helpers:

1. the starting roadblock among the roadblocks / connectors within 1 m of the rear axle (else the
   nearest of each layer), judged by the nearest baseline vertex of each interior lane (heading
   error < π/4, distance < 3 m), on-route candidates first, smallest distance wins;
2. an off-route start is linked to the route by a backward BFS (depth ≤ 15) toward the first route
   block, failing that by a forward BFS (depth ≤ 30) to one of the first three route blocks;
3. consecutive route blocks that are not linked are bridged by a forward BFS (depth ≤ 30);
4. the route is cut at the first roadblock connector overlapping an earlier connector by more
   than 1 m².

The BFS is NAVSIM's ``BreadthFirstSearchRoadBlock`` step for step: no visited set, a ``None`` depth
marker in the queue, parents keyed by ``id_depth`` (a later parent at the same depth overwrites an
earlier one).
"""

from __future__ import annotations

from collections import deque

import numpy as np
from shapely import STRtree
from shapely.geometry import Point, Polygon

from drift.data.geometry import polyline_headings, wrap_angle
from drift.data.map import ROADBLOCK, ROADBLOCK_CONNECTOR, MapLayers, Roadblock

PROXIMITY_RADIUS_M = 1.0  # navsim.md §3.14 step 1: roadblocks within 1 m of the rear axle
HEADING_ERROR_THRESHOLD = np.pi / 4  # navsim.md §3.14 step 1: heading error < π/4
DISPLACEMENT_ERROR_THRESHOLD_M = 3.0  # navsim.md §3.14 step 1: distance < 3 m
SEARCH_DEPTH_BACKWARD = 15  # navsim.md §3.14 step 1: backward BFS depth ≤ 15
SEARCH_DEPTH_FORWARD = 30  # navsim.md §3.14 step 1: forward BFS depth ≤ 30
FORWARD_TARGETS = 3  # navsim.md §3.14 step 1: forward BFS to one of the first 3 route blocks
MIN_BRIDGE_PATH = 3  # navsim.md §3.14 step 1: bridge only when the BFS path has ≥ 3 blocks
LOOP_OVERLAP_AREA_M2 = 1.0  # navsim.md §3.14 step 1: connector overlap > 1 m² cuts the route


def dedupe_route(layers: MapLayers, route_roadblock_ids: list[str]) -> list[str]:
    """``_load_route_dicts``: drop repeated ids keeping the order.

    Assumption: ids that are not in the map are dropped (NAVSIM's map lookup would return None and
    fail).
    """
    return [
        rb for rb in dict.fromkeys(str(r) for r in route_roadblock_ids) if rb in layers.roadblocks
    ]


def _nearest_baseline_vertex(
    layers: MapLayers, lane_id: str, xy: np.ndarray
) -> tuple[float, float]:
    """(displacement, heading) of the lane's baseline vertex nearest to ``xy`` (first on ties)."""
    points = layers.lanes[lane_id].centerline[:, :2]
    distances = ((points - xy[None]) ** 2.0).sum(axis=-1) ** 0.5
    k = int(np.argmin(distances))
    return float(distances[k]), float(polyline_headings(points)[k])


def _proximal_roadblocks(layers: MapLayers, xy: np.ndarray) -> list[Roadblock]:
    """``get_proximal_map_objects(point, 1 m, [ROADBLOCK, ROADBLOCK_CONNECTOR])``: the roadblocks
    then the connectors whose polygon meets the square of half-size 1 m (nuPlan queries an
    axis-aligned patch)."""
    patch = layers.patch(xy, PROXIMITY_RADIUS_M)
    blocks = [rb for rb in patch.roadblocks.values() if rb.layer == ROADBLOCK]
    return blocks + [rb for rb in patch.roadblocks.values() if rb.layer == ROADBLOCK_CONNECTOR]


def _nearest_roadblock_per_layer(layers: MapLayers, xy: np.ndarray) -> list[Roadblock]:
    """``get_distance_to_nearest_map_object`` (polygon distance), ROADBLOCK then CONNECTOR."""
    point = Point(float(xy[0]), float(xy[1]))
    out = []
    for layer in (ROADBLOCK, ROADBLOCK_CONNECTOR):
        blocks = [rb for rb in layers.roadblocks.values() if rb.layer == layer]
        if blocks:
            distances = [point.distance(Polygon(rb.polygon)) for rb in blocks]
            out.append(blocks[int(np.argmin(distances))])
    return out


def current_roadblock_candidates(
    layers: MapLayers, rear_axle: np.ndarray, route_ids: list[str]
) -> tuple[Roadblock, list[Roadblock]]:
    """``get_current_roadblock_candidates``: (most promising roadblock, candidates).

    A roadblock is appended once per qualifying interior lane (as NAVSIM does), so the candidate
    list can repeat a roadblock.
    """
    xy = np.asarray(rear_axle[:2], dtype=np.float64)
    heading = float(rear_axle[2])
    candidates_all = _proximal_roadblocks(layers, xy) or _nearest_roadblock_per_layer(layers, xy)
    if not candidates_all:
        raise ValueError("route correction: the map has no roadblocks")
    route = set(route_ids)
    on_route, on_route_err, others, others_err = [], [], [], []
    block_err = []
    for rb in candidates_all:
        best_displacement = np.inf
        for lane_id in rb.lane_ids:
            if lane_id not in layers.lanes:
                continue
            displacement, lane_heading = _nearest_baseline_vertex(layers, lane_id, xy)
            heading_error = abs(float(wrap_angle(lane_heading - heading)))
            best_displacement = min(best_displacement, displacement)
            if (
                heading_error < HEADING_ERROR_THRESHOLD
                and displacement < DISPLACEMENT_ERROR_THRESHOLD_M
            ):
                if rb.id in route:
                    on_route.append(rb), on_route_err.append(displacement)
                else:
                    others.append(rb), others_err.append(displacement)
        block_err.append(best_displacement)
    if on_route:  # prefer on-route roadblocks
        return on_route[int(np.argmin(on_route_err))], on_route
    if others:  # fall back to the most promising candidate
        return others[int(np.argmin(others_err))], others
    return candidates_all[int(np.argmin(block_err))], candidates_all


def bfs_roadblocks(
    layers: MapLayers, start_id: str, targets: list[str], max_depth: int, forward: bool = True
) -> tuple[list[str], bool]:
    """``BreadthFirstSearchRoadBlock.search``: (path ids, found). A forward path runs start →
    target, a backward one target → start (NAVSIM reverses only forward paths).

    Assumption: incoming / outgoing ids missing from the map are skipped (nuPlan only returns
    objects).
    """
    blocks = layers.roadblocks
    start = blocks[start_id]
    target_set = set(targets)
    queue: deque[Roadblock | None] = deque([start, None])
    parent: dict[str, Roadblock | None] = {f"{start.id}_1": None}
    path_found = False
    end_edge, end_depth, depth = start, 1, 1
    while queue:
        current = queue.popleft()
        if depth > max_depth:  # early exit
            break
        if current is None:  # depth marker
            depth += 1
            queue.append(None)
            if queue[0] is None:
                break
            continue
        if current.id in target_set and depth <= max_depth:  # goal
            end_edge, end_depth, path_found = current, depth, True
            break
        for next_id in current.outgoing if forward else current.incoming:
            nxt = blocks.get(next_id)
            if nxt is None:
                continue
            queue.append(nxt)
            parent[f"{nxt.id}_{depth + 1}"] = current
            end_edge, end_depth = nxt, depth + 1
    path = [end_edge.id]
    edge, d = end_edge, end_depth
    while parent.get(f"{edge.id}_{d}") is not None:
        edge = parent[f"{edge.id}_{d}"]
        path.append(edge.id)
        d -= 1
    if forward:
        path.reverse()
    return path, path_found


def remove_route_loops(layers: MapLayers, route_ids: list[str]) -> list[str]:
    """``remove_route_loops``: truncate at the first roadblock connector whose polygon overlaps an
    earlier connector of the route by more than 1 m² (bounding-box candidates, then intersection
    area)."""
    seen: list[Polygon] = []
    loop_idx = None
    for idx, rb_id in enumerate(route_ids):
        rb = layers.roadblocks[rb_id]
        if rb.layer != ROADBLOCK_CONNECTOR:
            continue
        polygon = Polygon(rb.polygon)
        if not seen:
            seen.append(polygon)
            continue
        tree = STRtree(seen)
        for k in tree.query(polygon):
            if seen[int(k)].intersection(polygon).area > LOOP_OVERLAP_AREA_M2:
                loop_idx = idx
                break
        if loop_idx:
            break
        seen.append(polygon)
    return route_ids[:loop_idx] if loop_idx else route_ids


def correct_route(
    layers: MapLayers, ego_state: np.ndarray, route_roadblock_ids: list[str]
) -> list[str]:
    """``route_roadblock_correction`` (navsim.md §3.14 step 1) around the rear axle of ``ego_state``
    ((11,) state vector or (x, y, heading)); returns the corrected roadblock ids."""
    return fixed_route(layers, *route_start(layers, ego_state, route_roadblock_ids))


def route_start(
    layers: MapLayers, ego_state: np.ndarray, route_roadblock_ids: list[str]
) -> tuple[list[str], str, list[str]]:
    """What the correction's fixes start from: the route's roadblock ids in the map (deduped),
    the roadblock the rear axle is on and the candidate roadblocks around it (their ids)."""
    ids = dedupe_route(layers, route_roadblock_ids)
    if not ids:
        raise ValueError("route correction: no route roadblock is in the map")
    rear_axle = np.asarray(ego_state[:3], dtype=np.float64)
    start, candidates = current_roadblock_candidates(layers, rear_axle, ids)
    return ids, start.id, [rb.id for rb in candidates]


def fixed_route(
    layers: MapLayers, route_ids: list[str], start: str, candidate_ids: list[str]
) -> list[str]:
    """The correction's three fixes, in order, given :func:`route_start`'s answer; depends only
    on the map and these ids (drift/scoring/fast/pdm_share.py remembers it per ids)."""
    ids = list(route_ids)
    # Fix 1: the ego starts off-route
    if start not in ids:
        path, found = bfs_roadblocks(
            layers, ids[0], candidate_ids, SEARCH_DEPTH_BACKWARD, forward=False
        )
        if found:
            ids[:0] = path[:-1]
        else:
            path, found = bfs_roadblocks(
                layers, start, ids[:FORWARD_TARGETS], SEARCH_DEPTH_FORWARD, forward=True
            )
            if found:
                end_idx = int(np.argmax(np.array(ids) == path[-1]))
                ids = path + ids[end_idx + 1 :]

    # Fix 2: bridge consecutive roadblocks that are not linked
    bridges: dict[int, list[str]] = {}
    for i in range(len(ids) - 1):
        if ids[i] in layers.roadblocks[ids[i + 1]].incoming:
            continue
        path, found = bfs_roadblocks(
            layers, ids[i], [ids[i + 1]], SEARCH_DEPTH_FORWARD, forward=True
        )
        if found and path and len(path) >= MIN_BRIDGE_PATH:
            bridges[i] = path[1:-1]
    offset = 1
    for i, path in bridges.items():
        ids[i + offset : i + offset] = path
        offset += len(path)

    # Fix 3: cut route loops
    return remove_route_loops(layers, ids)


__all__ = [
    "bfs_roadblocks",
    "correct_route",
    "current_roadblock_candidates",
    "dedupe_route",
    "fixed_route",
    "remove_route_loops",
    "route_start",
]
