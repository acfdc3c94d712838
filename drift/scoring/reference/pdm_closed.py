"""NAVSIM's PDM-Closed reference planner on MapLayers (navsim.md §3.14; NAVSIM v1.1 pdm_planner).

What ``MetricCacheProcessor.compute_metric_cache`` runs once per scene, step by step:

1. route correction (:mod:`drift.scoring.reference.route_correction`);
2. the drivable map, 100 m around the ego centre (:func:`drift.scoring.metric_cache.drivable_map`);
3. the starting lane and 4. the centerline (Dijkstra over the route lanes, PDMPath);
5. the forecast (``PDMObservation.update``): the **current** detections (t = 0) within 100 m of the
   ego centre, nearest 50 vehicles / 25 pedestrians / 10 bicycles / 50 static objects, agents moved
   at constant velocity along their (possibly flipped) heading, static objects fixed, red on-route
   lane connectors as obstacles; 26 maps at 0.2 s, indexed by t // 2;
6. the IDM unroll of 3 paths (centerline, −1 m, +1 m) × 5 speed-limit fractions;
7. simulation (:func:`drift.scoring.reference.simulation.simulate_proposals`), scoring, argmax (the first
   maximum), the winner extended to 50 steps. NAVSIM v1.1's metric cache ranks with the v1
   PDMScorer (:func:`drift.scoring.reference.pdm_score.score_proposals_v1`), HEAD's with the v2 one
   (:func:`drift.scoring.reference.pdm_score.score_proposals_v2`, navsim.md §3.14 step 7 and §4.1: "the v2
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
  :func:`detections`);
- route ids missing from the map are dropped (NAVSIM would fail on them);
- candidates are taken in index order where NAVSIM takes an STRtree query order (lead obstacle),
  which only matters for exact distance ties; the starting-lane query uses an STRtree with NAVSIM's
  node capacity 10;
- the 15 proposals are scored on the drivable-map polygons that contain at least one ego point
  (exactly the same scores as with the full map, see :func:`_polygons_near`).

Why over 400 lines: the IDM proposal generator and the planner loop are one unit of NAVSIM
(``PDMGenerator`` + ``AbstractPDMClosedPlanner``); its paths and route are in
:mod:`drift.scoring.reference.pdm_path`, its forecast in :mod:`drift.scoring.reference.pdm_forecast`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely
import shapely.ops
from shapely.geometry import Point

from drift.data.geometry import wrap_angle
from drift.data.map import MapLayers
from drift.scoring.constants import (
    EGO_LENGTH,
    EGO_WIDTH,
    STATE_SIZE,
    VX,
    X,
    Y,
)
from drift.scoring.ego import ego_centres, ego_corners
from drift.scoring.metric_cache import MetricCache, Observation
from drift.scoring.reference.pdm_forecast import (
    INTERVAL_S,
    INTERVAL_US,
    NUM_PROPOSAL_POSES,
    NUM_TRAJECTORY_POSES,
    Forecast,
    build_forecast,
    detections,
    scoring_observation,
)
from drift.scoring.reference.pdm_path import (
    DrivableMap,
    PDMPath,
    baseline_path,
    dijkstra_lanes,
    discrete_centerline,
    ego_footprints,
    parallel_discrete_path,
    route_centerline,
    route_lane_ids_of,
    starting_lane,
)
from drift.scoring.reference.pdm_score import score_proposals_v1, score_proposals_v2
from drift.scoring.reference.route_correction import correct_route, dedupe_route
from drift.scoring.reference.simulation import interpolate_states, simulate_proposals

LATERAL_OFFSETS = (-1.0, 1.0)  # navsim.md §3.14: lateral_offsets, positive = left (heading + π/2)
SPEED_LIMIT_FRACTIONS = np.array([0.2, 0.4, 0.6, 0.8, 1.0])  # navsim.md §3.14: BatchIDMPolicy
FALLBACK_TARGET_VELOCITY = 15.0  # navsim.md §3.14: m/s when the lane has no speed limit
MIN_GAP_TO_LEAD_AGENT = 1.0  # navsim.md §3.14: s₀ [m]
HEADWAY_TIME = 1.5  # navsim.md §3.14: T [s]
ACCEL_MAX = 1.5  # navsim.md §3.14: a [m/s²]
DECEL_MAX = 3.0  # navsim.md §3.14: b [m/s²]
ACCELERATION_EXPONENT = 10  # navsim.md §3.14: δ, hard-coded
LEADING_AGENT_UPDATE_RATE = 2  # navsim.md §3.14 step 6: leading obstacle recomputed every 2 steps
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
# proposals: IDM unroll along 3 paths (navsim.md §3.14 step 6, PDMGenerator + BatchIDMPolicy)
# --------------------------------------------------------------------------------------------------
class _Generator:
    """``PDMGenerator``: 3 paths × 5 policies, proposal index = lateral · 5 + longitudinal."""

    def __init__(
        self, paths: list[PDMPath], forecast: Forecast, ego_state: np.ndarray, speed_limit: float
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
            footprints = ego_footprints(self.state[idcs, t - 1])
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
        relative = float(wrap_angle(self.forecast.heading[obj] - ego_heading))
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
def _polygons_near(dmap: DrivableMap, simulated: np.ndarray) -> np.ndarray:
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
    :func:`detections`); ``red_connectors`` the ids of the lane connectors whose light is red.
    """
    ego_state = np.asarray(ego_state, dtype=np.float64)
    # 1. route correction (on the first iteration, with the rear-axle pose)
    # (the planner reloads its route dicts from the corrected ids, dropping repeats)
    route_ids = dedupe_route(layers, correct_route(layers, ego_state, route_roadblock_ids))
    route_lanes = route_lane_ids_of(layers, route_ids)
    # 2. drivable map around the ego centre
    dmap = DrivableMap.build(layers, ego_state)
    # 5. forecast (NAVSIM updates the observation before the proposal paths)
    forecast = build_forecast(
        layers, ego_state, detections(observation), red_connectors, route_lanes
    )
    # 3.–4. starting lane, centerline and the two lateral offsets
    start = starting_lane(layers, ego_state, route_lanes, dmap)
    discrete, centerline_lanes = discrete_centerline(layers, route_ids, route_lanes, start)
    centerline = PDMPath(discrete)
    paths = [centerline] + [PDMPath(parallel_discrete_path(discrete, o)) for o in LATERAL_OFFSETS]
    # 6. IDM unroll of the 15 proposals (target velocity from the starting lane's speed limit)
    generator = _Generator(paths, forecast, ego_state, float(layers.lanes[start].speed_limit_mps))
    proposals = generator.generate_proposals()
    # 7. simulate, score on the forecast, choose, extend
    references = np.zeros((len(proposals), NUM_PROPOSAL_POSES + 1, STATE_SIZE))
    references[..., :3] = proposals[:, : NUM_PROPOSAL_POSES + 1]
    simulated = simulate_proposals(references, ego_state)
    near = _polygons_near(dmap, simulated)
    cache = proposal_cache(time_us, ego_state, forecast, dmap, near, route_lanes, centerline)
    metrics = score_proposals_v1(cache, simulated)
    metrics_v2 = score_proposals_v2(cache, simulated, v1=metrics)  # reuses v1's areas, NC, TTC
    result = ranked_result(
        generator, cache, metrics, metrics_v2, proposals, simulated, route_ids, start,
        centerline_lanes,
    )  # fmt: skip
    result.debug.update(
        forecast_tokens=forecast.tokens,
        collided=[t for t, c in zip(forecast.tokens, forecast.collided, strict=True) if c],
    )
    return result


def proposal_cache(
    time_us: int,
    ego_state: np.ndarray,
    forecast: Forecast,
    dmap: DrivableMap,
    near: np.ndarray,
    route_lanes: list[str],
    centerline: PDMPath,
) -> MetricCache:
    """The metric cache PDM-Closed scores its simulated proposals on (navsim.md §3.14 step 7):
    the forecast's objects, the drivable polygons ``near`` the proposals, the route and the
    centerline; no PDM reference (zeros at the 0.1 s time points of the plan)."""
    times_us = int(time_us) + INTERVAL_US * np.arange(NUM_TRAJECTORY_POSES + 1, dtype=np.int64)
    return MetricCache(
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


def ranked_result(
    generator: Any,  # noqa: ANN401 (_Generator or the fast path's BatchGenerator: extend, lead, idm)
    cache: MetricCache,
    metrics: dict,
    metrics_v2: dict,
    proposals: np.ndarray,
    simulated: np.ndarray,
    route_ids: list[str],
    start: str,
    centerline_lanes: list[str],
) -> PDMClosedResult:
    """Simulate once, rank twice (navsim.md §3.14 step 7): the v1- and v2-ranked choices among
    the scored proposals, each extended to 50 steps and stored as PDM-Closed's trajectory."""
    # np.argmax takes the first maximum, so a tie (e.g. TLC 0 for every proposal when the ego
    # starts on a red connector) goes to 0
    times_us = cache.pdm_times_us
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
        centerline=cache.centerline,
        route_lane_ids=cache.route_lane_ids,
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
            "raw_states": raw,
            "raw_states_v2": raw_v2,
            "scoring_cache": cache,
        },
    )


def _extended(generator: Any, proposal: int) -> np.ndarray:  # noqa: ANN401 (as ranked_result)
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
