"""Closed-loop episode metrics and the closed-loop score, from the scorer's own pieces.

An episode is scored the way NAVSIM scores a 4 s proposal (navsim.md §3.6–3.12, §4.1), over the
whole driven trajectory instead: every function of drift/scoring/reference/metrics.py is
per-proposal and works for any number of steps T. The map is the scorer's drivable map
(``metric_cache.drivable_map``) over a square covering the episode, the route is corrected and
its centerline built as PDM-Closed does for the metric cache (navsim.md §3.14 steps 1–4).

The combined score follows nuPlan's closed-loop score (CLS) as nuPlan documents it
(nuplan-devkit docs/nuplan_metrics_aggeregation.md, "Planner score in each scenario based on the
driven trajectory in challenges 2 and 3", with the thresholds of docs/metrics_description.md);
see :func:`closed_loop_score` and docs/closed_loop.md for every deviation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely
from shapely.geometry import Polygon

from drift.closed_loop.frames import AgentFrame
from drift.data.map import LANE_CONNECTOR, MAP_RADIUS, MapLayers
from drift.data.scene import TL_GREEN, TL_RED
from drift.data.synth.scenes import TL_CODE, SceneCutter
from drift.errors import DriftError
from drift.scoring.constants import NON_DRIVABLE_AREA, ONCOMING_TRAFFIC, STATE_SIZE, VX, VY, X, Y
from drift.scoring.ego import ego_centres, ego_corners
from drift.scoring.metric_cache import (
    RED_LIGHT_PREFIX,
    drivable_map,
    observation_from_tracks,
)
from drift.scoring.reference import metrics as M
from drift.scoring.reference.comfort import comfort
from drift.scoring.reference.pdm_path import route_centerline, route_lane_ids_of
from drift.scoring.reference.route_correction import correct_route, dedupe_route

MODES = ("reactive", "log-replay")
# nuPlan docs/metrics_description.md, "Ego progress along the expert's route ratio":
# score_progress_threshold = 0.1 m (floor of both progresses in the ratio)
SCORE_PROGRESS_THRESHOLD_M = 0.1
# nuPlan docs/metrics_description.md, "Making progress": min_progress_threshold = 0.2
MIN_PROGRESS_RATIO = 0.2
# nuPlan docs/nuplan_metrics_aggeregation.md, speed_limit_compliance:
# max_overspeed_value_threshold = 2.23 m/s (~5 mph)
MAX_OVERSPEED_MPS = 2.23
TTC_LOOKAHEAD = max(M.TTC_OFFSETS)  # navsim.md §3.10: observation steps t + 9 are needed
# nuPlan drivable_area_compliance_statistics.yaml: max_violation_threshold = 0.3 m, the distance
# a corner may stray off the drivable area (NAVSIM's DAC has none: dac_tolerance_m=0)
DAC_TOLERANCE_M = 0.3
# nuPlan docs/nuplan_metrics_aggeregation.md: weights of the weighted average in a scenario score
CLS_WEIGHTS = {
    "progress_ratio": 5.0,  # ego_progress_along_expert_route
    "time_to_collision": 5.0,  # time_to_collision_within_bound
    "speed_limit_compliance": 4.0,  # speed_limit_compliance
    "comfort": 2.0,  # ego_is_comfortable
}
# multiplying metrics: nuPlan's four, then NAVSIM v2's red lights (navsim.md §4.1) and a planner
# fault (issue 18: a crash or NaN plan ends the episode with an infraction)
CLS_MULTIPLIERS = (
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "ego_makes_progress",
    "traffic_light_compliance",
    "no_planner_error",
)
# the infraction kinds whose first time metrics report ("first_<kind>_s")
INFRACTIONS = ("collision", "drivable_area", "driving_direction", "red_light", "ttc")


@dataclass
class EpisodeRecord:
    """One driven episode: what the metrics need, all at the same 10 Hz steps.

    ``states`` (T, 11) scorer state vectors of the driven ego (rear axle, global frame), row 0 at
    the takeover; ``boxes[t]`` the other agents at states[t] as ``observation_from_tracks`` takes
    them (dicts token, type, is_agent, x, y, heading, length, width, vx, vy; box centres);
    ``red_connectors[t]`` the red lane-connector ids at states[t] (:func:`red_connectors`);
    ``route_lane_ids`` the ego's route lanes (uncorrected, as a scene's); ``human_states``
    (T_h, ≥ 3) the logged ego's rear-axle poses over the same time (x, y, heading first);
    ``plans`` (D, 8, 3) the plan of each decision.
    """

    token: str
    planner: str
    mode: str  # "reactive" | "log-replay"
    seed: int
    states: np.ndarray
    boxes: list[list[dict]]
    red_connectors: list[set[str]]
    route_lane_ids: list[str]
    human_states: np.ndarray
    plans: np.ndarray = field(default_factory=lambda: np.zeros((0, 8, 3)))
    end_reason: str = "time"  # "time", "route_end", "log_end", "planner_error", ...
    error: str = ""
    tracker: str = "lqr"  # how plans were driven: lqr | perfect (track.py)
    decision_hz: float = 2.0  # how often the planner was asked (episode.py DECISION_HZ)
    dt: float = 0.1  # navsim.md §3.1: 10 Hz


@dataclass
class EpisodeMap:
    """The four fields ``reference.metrics.ScoringMap`` reads from a metric cache."""

    map_ids: list[str]
    map_types: list[str]
    map_polygons: list[np.ndarray]
    route_lane_ids: list[str]


def red_connectors(cutter: SceneCutter, frame: AgentFrame) -> set[str]:
    """The on-map lane connectors whose signal is red in ``frame``, mapped as the scene cutter
    maps SUMO signals (scenes.py ``tl_of_connector`` and ``TL_CODE``): 'r' and 'u' (red-yellow)
    are red, yellow is not (navsim.md §1.2)."""
    if len(frame.tl_states) != len(cutter.log.tl_ids):
        raise DriftError(
            f"frame at step {frame.step}: {len(frame.tl_states)} traffic-light states for the "
            f"log's {len(cutter.log.tl_ids)} traffic lights"
        )
    reds = set()
    for cid, (light, link) in cutter.tl_of_connector.items():
        state = frame.tl_states[light]
        code = TL_CODE.get(state[link], TL_GREEN) if link < len(state) else TL_GREEN
        if code == TL_RED and cid in cutter.layers.lanes:
            reds.add(cid)
    return reds


def _check(record: EpisodeRecord) -> np.ndarray:
    states = np.asarray(record.states, dtype=np.float64)
    if states.ndim != 2 or states.shape[1] != STATE_SIZE or len(states) < 2:
        raise DriftError(f"episode {record.token}: states of shape {states.shape}; expected "
                         f"(T ≥ 2, {STATE_SIZE})")  # fmt: skip
    if not np.isfinite(states).all():
        raise DriftError(f"episode {record.token}: the driven states hold NaN or inf")
    for name in ("boxes", "red_connectors"):
        if len(getattr(record, name)) != len(states):
            raise DriftError(f"episode {record.token}: {len(getattr(record, name))} {name} "
                             f"steps for {len(states)} states; give one per state, row 0 "
                             "included")  # fmt: skip
    if record.mode not in MODES:
        raise DriftError(f"episode {record.token}: mode {record.mode!r}; use one of {MODES}")
    return states


def episode_map(layers: MapLayers, states: np.ndarray, route_lane_ids: list[str]) -> EpisodeMap:
    """The drivable map (navsim.md §2 order) of a square covering every ego centre of the
    episode with the scorer's 100 m margin, and the given route lanes."""
    centres = ego_centres(states)
    low, high = centres.min(axis=0), centres.max(axis=0)
    radius = float((high - low).max()) / 2 + MAP_RADIUS
    ids, types, polygons = drivable_map(layers, (low + high) / 2, radius)
    return EpisodeMap(ids, types, polygons, list(route_lane_ids))


def corrected_route(
    layers: MapLayers, state: np.ndarray, route_lane_ids: list[str]
) -> tuple[list[str], np.ndarray]:
    """Route lanes after NAVSIM's route correction at ``state`` and the PDM-Closed centerline
    (K, 3) along them: what the metric cache stores (navsim.md §3.14 steps 1–4)."""
    blocks = list(dict.fromkeys(layers.lanes[i].roadblock_id for i in route_lane_ids
                                if i in layers.lanes))  # fmt: skip
    if not blocks:
        raise DriftError("episode: no route lane is on the map")
    corrected = dedupe_route(layers, correct_route(layers, state, blocks))
    return route_lane_ids_of(layers, corrected), route_centerline(layers, state, corrected)


def _first_time(steps: np.ndarray, dt: float) -> float | None:
    hits = np.flatnonzero(steps)
    return round(float(hits[0]) * dt, 6) if len(hits) else None


def _index_time(index: int, dt: float) -> float | None:
    return round(index * dt, 6) if index >= 0 else None


def _oncoming_windows(states: np.ndarray, areas: np.ndarray) -> np.ndarray:
    """(T,) the metres driven against the route over each 1 s window: DDC's S_t (navsim.md §3.9,
    v1: no intersection exemption), as ``driving_direction_compliance`` sums them."""
    centres = ego_centres(states)
    d = np.concatenate([[0.0], np.linalg.norm(np.diff(centres, axis=0), axis=-1)])
    d = np.where(areas[:, ONCOMING_TRAFFIC], d, 0.0)
    return np.array([d[max(0, t - M.DDC_HORIZON) : t + 1].sum() for t in range(len(d))])


def _red_lights(layers: MapLayers, record: EpisodeRecord) -> list[tuple[list[str], list]]:
    """Per step, the red connectors of the uncorrected route as the observation's red-light
    polygons (navsim.md §4.1, ``metric_cache.red_light_steps`` with live states per step)."""
    route = set(record.route_lane_ids)
    out = []
    for reds in record.red_connectors:
        ids = sorted((c for c in reds if c in route and c in layers.lanes), key=str)
        out.append(
            ([f"{RED_LIGHT_PREFIX}{c}" for c in ids], [layers.lanes[c].polygon for c in ids])
        )
    return out


def _first_red_light(states: np.ndarray, red_lights: list) -> int | None:
    """The first step whose ego polygon meets a red-light polygon (TLC's test, navsim.md §4.1)."""
    corners = ego_corners(states)
    for t, (_, polygons) in enumerate(red_lights):
        ego = Polygon(corners[t])
        if any(ego.intersects(Polygon(p)) for p in polygons):
            return t
    return None


def _connector_overlaps(layers: MapLayers, route: set[str], states: np.ndarray) -> list[set]:
    """Per step, the route connectors the ego polygon meets (red or not)."""
    polygons = {c: Polygon(layers.lanes[c].polygon) for c in sorted(route, key=str)
                if c in layers.lanes and layers.lanes[c].layer == LANE_CONNECTOR}  # fmt: skip
    egos = [Polygon(quad) for quad in ego_corners(states)]
    return [{c for c, p in polygons.items() if ego.intersects(p)} for ego in egos]


def first_red_light_entry(
    layers: MapLayers, record: EpisodeRecord, states: np.ndarray
) -> int | None:
    """The first step at which the ego enters a route connector that is red at that step (closed
    loop's red-light rule): over 15 s a light turns red while the ego is still crossing on its
    green or yellow, which NAVSIM's 4 s test (on a red connector at any step) calls running it.
    An ego on a red connector at the takeover has not entered it."""
    route = set(record.route_lane_ids)
    on = _connector_overlaps(layers, route, states)
    for t in range(1, len(on)):
        if (on[t] - on[t - 1]) & record.red_connectors[t]:
            return t
    return None


def _outside_distance(smap: M.ScoringMap, states: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """(T,) the largest distance of an ego corner from the drivable area at each of ``steps``
    (0 elsewhere): nuPlan's drivable-area violation."""
    drivable = shapely.union_all([smap.polygons[i] for i in smap.drivable_index])
    out = np.zeros(len(states))
    corners = ego_corners(states)
    for t in steps:
        out[t] = float(max(shapely.distance(drivable, shapely.points(corners[t]))))
    return out


def _lane_speed_limit(layers: MapLayers, lane_id: str) -> float:
    """nuPlan: a lane's limit; a connector's is the max of its incoming and outgoing lanes'."""
    lane = layers.lanes[lane_id]
    if lane.layer != LANE_CONNECTOR:
        return float(lane.speed_limit_mps)
    ends = [layers.lanes[i].speed_limit_mps for i in lane.incoming + lane.outgoing
            if i in layers.lanes]  # fmt: skip
    return float(max(ends)) if ends else float(lane.speed_limit_mps)


def speed_limit_compliance(
    smap: M.ScoringMap, layers: MapLayers, states: np.ndarray, dt: float
) -> float:
    """nuPlan's speed_limit_compliance: max(0, 1 − ∫ overspeed dt / (2.23 m/s · duration)).

    The ego is associated with the lanes containing its centre (route lanes first); with
    several, the highest limit counts; off every lane there is no limit."""
    centres = ego_centres(states)
    inside = smap.contains(smap.lane_index, centres)  # (L, T)
    on_route = np.isin(smap.lane_index, smap.route_lane_index)
    limits = np.array([_lane_speed_limit(layers, smap.ids[i]) for i in smap.lane_index])
    speed = np.hypot(states[:, VX], states[:, VY])
    over = np.zeros(len(states))
    for t in range(len(states)):
        hits = inside[:, t] & on_route if (inside[:, t] & on_route).any() else inside[:, t]
        if hits.any():
            over[t] = max(0.0, speed[t] - float(limits[hits].max()))
    duration = dt * (len(states) - 1)
    return float(max(0.0, 1.0 - dt * over.sum() / (MAX_OVERSPEED_MPS * duration)))


def _progress(line: np.ndarray, poses: np.ndarray) -> float:
    """Raw progress of the ego centre along the centerline (navsim.md §3.11) of (n, ≥ 3) poses."""
    states = np.zeros((1, len(poses), STATE_SIZE))
    states[0, :, :3] = np.asarray(poses, dtype=np.float64)[:, :3]
    return float(M.raw_progress(line, states)[0])


def episode_metrics(
    record: EpisodeRecord,
    layers: MapLayers,
    comfort_version: str = "v2",
    dac_tolerance_m: float = DAC_TOLERANCE_M,
    red_light_entry: bool = True,
) -> dict[str, Any]:
    """The metrics of one episode (floats; ``first_<kind>_s`` the time of the first infraction
    of each kind in seconds from the takeover, None when there is none).

    NC, DAC, DDC (v1 rule, no intersection exemption), TTC and comfort are NAVSIM's functions
    over the T driven steps; TLC is v2's on the per-step red lights; progress is the ego centre's
    along the corrected route's centerline, and its ratio to the logged human's over the same
    time is nuPlan's ego_progress_along_expert_route. ``comfort_version`` "v2" uses nuPlan's
    filter windows (8 / 15 steps), the meaningful choice over 15 s; "v1" fits one window over
    all T steps, which is the scorer's PDMS comfort when T = 41. ``dac_tolerance_m``: how far
    a corner may stray off the drivable area (nuPlan's 0.3 m; 0 is NAVSIM's DAC);
    ``red_light_entry``: a red light counts when the ego enters a red connector (True), or
    whenever it is on one (NAVSIM's TLC).
    """
    states = _check(record)
    dt = float(record.dt)
    T = len(states)
    route_lanes, centerline = corrected_route(layers, states[0], record.route_lane_ids)
    smap = M.ScoringMap(episode_map(layers, states, route_lanes))
    red_lights = _red_lights(layers, record)
    observation = observation_from_tracks(record.boxes, red_lights)
    trees = M.step_trees(observation)
    batch = states[None]
    areas = M.ego_areas(smap, batch)
    nc, collision_idx = M.no_at_fault_collisions(observation, trees, batch, areas)
    ttc_last = T - 1 - TTC_LOOKAHEAD  # navsim.md §3.10 [v2]: t + 9 must be observed
    ttc, ttc_idx = 1.0, -1
    if ttc_last >= 0:
        rear_in_intersection = M.points_in_layer(smap, smap.intersection_index, states[:, [X, Y]])[
            None
        ]
        ttc_values, ttc_first = M.time_to_collision(
            observation, trees, batch, areas, rear_in_intersection, ttc_last
        )
        ttc, ttc_idx = float(ttc_values[0]), int(ttc_first[0])

    human = np.asarray(record.human_states, dtype=np.float64)
    same = min(T, len(human))
    ego_progress = _progress(centerline, states)
    ego_same = _progress(centerline, states[:same]) if same >= 2 else 0.0
    human_progress = _progress(centerline, human[:same]) if same >= 2 else 0.0
    # nuPlan docs/nuplan_metrics_aggeregation.md, ego_progress_along_expert_route
    floor = SCORE_PROGRESS_THRESHOLD_M
    ratio = min(1.0, max(ego_same, floor) / max(human_progress, floor))

    if red_light_entry:
        red_step = first_red_light_entry(layers, record, states)
    else:
        red_step = _first_red_light(states, red_lights)
    off = areas[0, :, NON_DRIVABLE_AREA].astype(bool)
    if dac_tolerance_m > 0 and off.any():
        off = _outside_distance(smap, states, np.flatnonzero(off)) > dac_tolerance_m
    first = {
        "collision": _index_time(int(collision_idx[0]), dt),
        "drivable_area": _first_time(off, dt),
        "driving_direction": _first_time(
            _oncoming_windows(states, areas[0]) >= M.DDC_COMPLIANCE, dt
        ),
        "red_light": _index_time(red_step, dt) if red_step is not None else None,
        "ttc": _index_time(ttc_idx, dt),
    }
    out: dict[str, Any] = {
        "no_at_fault_collisions": float(nc[0]),
        "drivable_area_compliance": float(not off.any()),
        "driving_direction_compliance": float(
            M.driving_direction_compliance(batch, areas, None)[0]
        ),
        "traffic_light_compliance": float(red_step is None),
        "ego_makes_progress": float(ratio >= MIN_PROGRESS_RATIO),
        "no_planner_error": float(record.end_reason != "planner_error"),
        "time_to_collision": ttc,
        "speed_limit_compliance": speed_limit_compliance(smap, layers, states, dt),
        "comfort": float(comfort(batch, comfort_version)[0]),
        "ego_progress_m": ego_progress,
        "human_progress_m": human_progress,
        "progress_ratio": float(ratio),
        "duration_s": round(dt * (T - 1), 6),
    }
    out.update({f"first_{kind}_s": first[kind] for kind in INFRACTIONS})
    multiplier_kinds = ("collision", "drivable_area", "driving_direction", "red_light")
    times = [first[k] for k in multiplier_kinds if first[k] is not None]
    out["first_infraction_s"] = min(times) if times else None
    return out


def closed_loop_score(metrics: dict[str, Any]) -> float:
    """The closed-loop score of one episode, in [0, 1], modelled on nuPlan's CLS.

    score = Π multipliers · Σ wᵢ mᵢ / Σ wᵢ, as nuPlan documents its scenario score for challenges
    2 and 3 (nuplan-devkit docs/nuplan_metrics_aggeregation.md):
    - multipliers: no_at_fault_collisions (0 / 0.5 / 1), drivable_area_compliance,
      driving_direction_compliance, ego_makes_progress (progress ratio ≥ 0.2);
    - weighted: progress_ratio 5, time_to_collision 5, speed_limit_compliance 4, comfort 2.
    Deviations (docs/closed_loop.md): traffic_light_compliance is a multiplier, as in NAVSIM v2's
    EPDMS (navsim.md §4.1; nuPlan's CLS has no red-light metric); no_planner_error is a multiplier
    (issue 18: a crashed or NaN plan is an infraction); each metric is NAVSIM's version of the
    nuPlan metric (NC's 0.5 holds for any number of static-object collisions where nuPlan gives 0
    from the second on; DAC has no 0.3 m tolerance; DDC is NAVSIM's 2 m / 6 m rule with 0.5;
    TTC projects 0 … 0.9 s instead of nuPlan's 0.95 s bound over a 5 s horizon; progress is
    measured along the route centerline, not summed per frame along the expert's lanes).
    """
    missing = [k for k in (*CLS_MULTIPLIERS, *CLS_WEIGHTS) if k not in metrics]
    if missing:
        raise DriftError(f"closed-loop score: the metrics lack {', '.join(missing)}")
    multiplier = float(np.prod([float(metrics[k]) for k in CLS_MULTIPLIERS]))
    weighted = sum(w * float(metrics[k]) for k, w in CLS_WEIGHTS.items())
    return multiplier * weighted / sum(CLS_WEIGHTS.values())
