"""The PDM metrics per proposal, reference path: one (proposal, step) at a time, mirroring
navsim.md §3.6–3.11 and §4.1 line by line so it can be checked against the text."""

from __future__ import annotations

import numpy as np
import shapely
from shapely import STRtree
from shapely.geometry import LineString, Point, Polygon

from drift.data.map import CARPARK_AREA, INTERSECTION, LANE, LANE_CONNECTOR, ROADBLOCK
from drift.scoring.constants import (
    HEADING,
    MULTIPLE_LANES,
    NON_DRIVABLE_AREA,
    ONCOMING_TRAFFIC,
    VX,
    VY,
    X,
    Y,
)
from drift.scoring.ego import ego_centres, ego_corners
from drift.scoring.metric_cache import AGENT_CLASSES, MetricCache, Observation

STOPPED_SPEED = 5e-2  # navsim.md §3.7: ego / track speed ≤ 0.05 m/s counts as stopped
BEHIND_ANGLE = np.deg2rad(150.0)  # navsim.md §3.7: is_agent_behind, relative angle > 150°
AHEAD_ANGLE = np.deg2rad(30.0)  # navsim.md §3.7 / §3.10: is_agent_ahead, < 30°
TTC_OFFSETS = (0, 3, 6, 9)  # navsim.md §3.10: 0, 0.3, 0.6, 0.9 s
TTC_STOPPED_SPEED = 5e-3  # navsim.md §3.10 (stopped_speed_threshold)
DDC_HORIZON = 10  # navsim.md §3.9: int(1.0 / 0.1)
DDC_COMPLIANCE = 2.0  # navsim.md §3.9
DDC_VIOLATION = 6.0  # navsim.md §3.9
LK_DEVIATION = 0.5  # navsim.md §4.1: lane_keeping_deviation_limit
LK_HORIZON = 20  # navsim.md §4.1: ceil(2.0 / 0.1) consecutive steps


class ScoringMap:
    """The drivable-map polygons of one scene, with the lookups the metrics need."""

    def __init__(self, cache: MetricCache) -> None:
        self.polygons = [Polygon(p) for p in cache.map_polygons]
        self.types = np.array(cache.map_types)
        self.ids = list(cache.map_ids)
        route = set(cache.route_lane_ids)
        lane_like = np.isin(self.types, [LANE, LANE_CONNECTOR])
        self.lane_index = np.flatnonzero(lane_like)
        self.drivable_index = np.flatnonzero(
            np.isin(self.types, [ROADBLOCK, INTERSECTION, CARPARK_AREA])
        )
        self.route_lane_index = np.array(
            [i for i in self.lane_index if self.ids[i] in route], dtype=int
        )
        self.intersection_index = np.flatnonzero(self.types == INTERSECTION)

    def contains(self, index: np.ndarray, points: np.ndarray) -> np.ndarray:
        """(len(index), n) strict containment (shapely.vectorized.contains semantics, navsim.md §2)."""
        if len(index) == 0:
            return np.zeros((0, len(points)), dtype=bool)
        return np.stack(
            [shapely.contains_xy(self.polygons[i], points[:, 0], points[:, 1]) for i in index]
        )


def ego_areas(smap: ScoringMap, states: np.ndarray) -> np.ndarray:
    """(P, T, 3) bool MULTIPLE_LANES, NON_DRIVABLE_AREA, ONCOMING_TRAFFIC (navsim.md §3.6)."""
    corners = ego_corners(states)  # (P, T, 4, 2)
    centres = ego_centres(states)  # (P, T, 2)
    P, T = states.shape[:2]
    out = np.zeros((P, T, 3), dtype=bool)
    for p in range(P):
        for t in range(T):
            c = corners[p, t]
            lanes = smap.contains(smap.lane_index, c)  # (L, 4)
            lanes_touched = int(lanes.any(axis=1).sum())
            any_full = bool(lanes.all(axis=1).any()) if len(lanes) else False
            out[p, t, MULTIPLE_LANES] = lanes_touched > 1 and not any_full
            drivable = smap.contains(smap.drivable_index, c)
            out[p, t, NON_DRIVABLE_AREA] = int(drivable.any(axis=0).sum()) < 4
            route = smap.contains(smap.route_lane_index, centres[p, t][None])
            out[p, t, ONCOMING_TRAFFIC] = not bool(route.any())
    return out


def relative_angle(ego_pose: np.ndarray, point: np.ndarray) -> float:
    """arccos of the ego heading vector · the unit vector to the point (nuPlan idm utils).

    The dot product is clipped to [−1, 1] (navsim.md §3.7, a deliberate deviation): nuPlan does
    not clip, so a point exactly on the ego's heading line, whose dot product rounds one ulp past
    ±1 on some CPUs and not on others, gets NaN there (neither ahead (< 30°) nor behind (> 150°):
    onto TTC's ignore list); clipped, it is 0° / 180° whatever the CPU's rounding, as the geometry
    says. A point on the rear axle (0 / 0) stays NaN, as in nuPlan."""
    heading = np.array([np.cos(ego_pose[2]), np.sin(ego_pose[2])])
    vector = np.asarray(point, dtype=float) - ego_pose[:2]
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = heading @ (vector / np.linalg.norm(vector))
        return float(np.arccos(np.clip(cos, -1.0, 1.0)))


def step_trees(observation: Observation) -> list[tuple[STRtree | None, np.ndarray, list[Polygon]]]:
    trees = []
    for ids, corners in observation.steps:
        polys = [Polygon(c) for c in corners]
        trees.append((STRtree(polys) if polys else None, ids, polys))
    return trees


def no_at_fault_collisions(
    observation: Observation, trees: list, states: np.ndarray, areas: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """NC ∈ {0, 0.5, 1} (P,) and the first at-fault step (−1 for none), navsim.md §3.7."""
    P, T = states.shape[:2]
    corners = ego_corners(states)
    nc = np.ones(P)
    first = np.full(P, -1)
    for p in range(P):
        ignored: set[int] = set()
        for t in range(T):
            tree, ids, polys = trees[t]
            if tree is None:
                continue
            ego = Polygon(corners[p, t])
            for hit in tree.query(ego, predicate="intersects"):
                track = int(ids[hit])
                if track in ignored:
                    continue
                ego_speed = np.hypot(states[p, t, VX], states[p, t, VY])
                if ego_speed <= STOPPED_SPEED:
                    kind = "stopped_ego"
                elif (
                    not observation.is_agent[track]
                    or observation.first_speed[track] <= STOPPED_SPEED
                ):
                    kind = "stopped_track"
                elif (
                    relative_angle(
                        states[p, t, [X, Y, HEADING]], np.asarray(polys[hit].centroid.coords[0])
                    )
                    > BEHIND_ANGLE
                ):
                    kind = "active_rear"
                elif LineString([corners[p, t, 0], corners[p, t, 3]]).intersects(polys[hit]):
                    kind = "active_front"
                else:
                    kind = "active_lateral"
                at_fault = kind in ("active_front", "stopped_track") or (
                    kind == "active_lateral"
                    and (areas[p, t, MULTIPLE_LANES] or areas[p, t, NON_DRIVABLE_AREA])
                )
                if at_fault:
                    value = 0.0 if observation.types[track] in AGENT_CLASSES else 0.5
                    nc[p] = min(nc[p], value)
                    if first[p] < 0:
                        first[p] = t
                else:
                    ignored.add(track)
    return nc, first


def drivable_area_compliance(areas: np.ndarray) -> np.ndarray:
    """DAC (P,): 0 if NON_DRIVABLE_AREA at any step (navsim.md §3.8)."""
    return (~areas[..., NON_DRIVABLE_AREA].any(axis=1)).astype(float)


def driving_direction_compliance(
    states: np.ndarray, areas: np.ndarray, in_intersection: np.ndarray | None
) -> np.ndarray:
    """DDC (P,) ∈ {0, 0.5, 1} (navsim.md §3.9; v2 also zeroes steps in an intersection, §4.1)."""
    centres = ego_centres(states)
    step = np.linalg.norm(np.diff(centres, axis=1), axis=-1)
    d = np.concatenate([np.zeros((len(states), 1)), step], axis=1)
    d = np.where(areas[..., ONCOMING_TRAFFIC], d, 0.0)
    if in_intersection is not None:
        d = np.where(in_intersection, 0.0, d)
    P, T = d.shape
    window = np.array(
        [[d[p, max(0, t - DDC_HORIZON) : t + 1].sum() for t in range(T)] for p in range(P)]
    )
    worst = window.max(axis=1)
    return np.where(worst < DDC_COMPLIANCE, 1.0, np.where(worst < DDC_VIOLATION, 0.5, 0.0))


def time_to_collision(
    observation: Observation,
    trees: list,
    states: np.ndarray,
    areas: np.ndarray,
    rear_in_intersection: np.ndarray,
    last_step: int,
) -> tuple[np.ndarray, np.ndarray]:
    """TTC (P,) ∈ {0, 1} and its first step (navsim.md §3.10); t runs over 0 … last_step."""
    P = states.shape[0]
    corners = ego_corners(states)
    ttc = np.ones(P)
    first = np.full(P, -1)
    for p in range(P):
        ignored: set[int] = set()
        for t in range(last_step + 1):
            speed = float(np.hypot(states[p, t, VX], states[p, t, VY]))
            if speed < TTC_STOPPED_SPEED:
                continue
            heading = states[p, t, HEADING]
            direction = np.array([np.cos(heading), np.sin(heading)])
            ego_pose = states[p, t, [X, Y, HEADING]]
            violated = False
            for k in TTC_OFFSETS:
                tree, ids, polys = trees[t + k]
                if tree is None:
                    continue
                ego = Polygon(corners[p, t] + speed * direction * (0.1 * k))
                for hit in tree.query(ego, predicate="intersects"):
                    track = int(ids[hit])
                    if track in ignored:
                        continue
                    angle = relative_angle(ego_pose, np.asarray(polys[hit].centroid.coords[0]))
                    if angle < AHEAD_ANGLE:
                        violated = True
                    elif (
                        areas[p, t, MULTIPLE_LANES]
                        or areas[p, t, NON_DRIVABLE_AREA]
                        or rear_in_intersection[p, t]
                    ) and angle <= BEHIND_ANGLE:
                        violated = True
                    else:
                        ignored.add(track)
                    if violated:
                        break
                if violated:
                    break
            if violated:
                ttc[p], first[p] = 0.0, t
                break
    return ttc, first


def raw_progress(centerline: np.ndarray, states: np.ndarray) -> np.ndarray:
    """(P,) max(0, proj(c_T) − proj(c_0)) of the ego centre on the centerline (navsim.md §3.11)."""
    line = LineString(centerline[:, :2])
    centres = ego_centres(states)
    start = np.array([line.project(Point(c)) for c in centres[:, 0]])
    end = np.array([line.project(Point(c)) for c in centres[:, -1]])
    return np.maximum(0.0, end - start)


def traffic_light_compliance(observation: Observation, states: np.ndarray) -> np.ndarray:
    """TLC (P,): 0 if the ego polygon meets a red-light polygon at any step (navsim.md §4.1)."""
    corners = ego_corners(states)
    tlc = np.ones(len(states))
    for p in range(len(states)):
        for t, (_, polys) in enumerate(observation.red_lights[: states.shape[1]]):
            if not len(polys):  # no red light at this step: nothing to meet
                continue
            ego = Polygon(corners[p, t])
            if any(ego.intersects(Polygon(poly)) for poly in polys):
                tlc[p] = 0.0
                break
    return tlc


def lane_keeping(
    centerline: np.ndarray, states: np.ndarray, in_intersection: np.ndarray
) -> np.ndarray:
    """LK (P,) ∈ {0, 1} (navsim.md §4.1): 20 consecutive non-intersection steps > 0.5 m off."""
    line = LineString(centerline[:, :2])
    centres = ego_centres(states)
    lk = np.ones(len(states))
    for p in range(len(states)):
        counter = 0
        for t in range(states.shape[1]):
            if in_intersection[p, t]:
                continue
            counter = counter + 1 if line.distance(Point(centres[p, t])) > LK_DEVIATION else 0
            if counter >= LK_HORIZON:
                lk[p] = 0.0
                break
    return lk


def points_in_layer(smap: ScoringMap, index: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(n,) whether each point lies strictly inside any polygon of ``index``."""
    inside = smap.contains(index, points)
    return inside.any(axis=0) if len(inside) else np.zeros(len(points), dtype=bool)
