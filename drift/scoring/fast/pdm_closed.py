"""PDM-Closed (navsim.md §3.14) with its 15 proposals batched: the reference planner's answer, faster.

:func:`pdm_closed_fast` takes the inputs of :func:`drift.scoring.reference.pdm_closed.pdm_closed`
and returns the same :class:`~drift.scoring.reference.pdm_closed.PDMClosedResult` fields (states,
states_v2, centerline, route ids; ``debug`` a subset of the reference's). The route correction's
steps, starting lane, Dijkstra centerline and forecast are the reference functions themselves, the
simulator the fast path's (:func:`drift.scoring.fast.sim.simulate_batch`, pinv: bit-identical);
what changes is how the rest is computed:

- the IDM unroll (:class:`BatchGenerator`) steps all 3 paths × 5 policies together: which forecast
  objects meet each path's corridor, and where their centroids project on the path, is computed
  for every leading-agent update in one GEOS call each (corridors and forecast maps are fixed);
  poses are interpolated only for proposals with an object ahead at an update, and for all at
  the end; the IDM update runs over the 15 rows at once; the per-proposal choice of the lead (with
  the reference's shared-buffer quirk) stays a loop over the 15 rows;
- the 15 simulated proposals are scored with the fast scorer's kernels
  (:mod:`drift.scoring.fast.metrics`, :mod:`drift.scoring.fast.geom`), EP normalised across them
  as :func:`drift.scoring.reference.pdm_score.score_proposals_v1` /
  :func:`~drift.scoring.reference.pdm_score.score_proposals_v2` do (v2 reuses v1's areas, NC and
  TTC as the reference does);
- the drivable-map polygons kept for scoring (those strictly containing an ego point) are found
  with a bounding-box test before GEOS decides;
- the map's shapely polygons, the corrected route and the Dijkstra centerline are shared between
  the scenes on one map (the windows of one ego run): :mod:`drift.scoring.fast.pdm_share`.

Every step computes the same floats with the same operations as the reference (elementwise
numpy and GEOS on the same coordinates), so the chosen proposals and the stored trajectories are
identical; tests/test_pdm_closed_fast.py checks it scene by scene against the reference, and a
batch the fast kernels do not cover (:class:`~drift.scoring.fast.metrics.Fallback`) is scored by
the reference scorer.

Why over 400 lines: the batched IDM unroll and the batched scoring of its proposals are one unit
(PDMGenerator + the planner's scoring step), each read against its reference counterpart; the
shared map work is in :mod:`drift.scoring.fast.pdm_share`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import shapely

from drift.data.geometry import wrap_angle
from drift.data.map import MapLayers
from drift.scoring.aggregate import ep_v1, ep_v2, v1_score, v2_multiplier, v2_proposal_scores
from drift.scoring.constants import STATE_SIZE, VX, VY, X, Y
from drift.scoring.ego import ego_centres, ego_corners
from drift.scoring.fast.comfort import comfort_batch
from drift.scoring.fast.geom import boxes, build_maps, centerlines, csr, observation_boxes
from drift.scoring.fast.metrics import (
    Fallback,
    ddc_batch,
    ego_areas,
    lane_keeping_batch,
    nc_candidates,
    resolve_nc,
    resolve_ttc,
    traffic_lights,
    ttc_candidates,
)
from drift.scoring.fast.pdm_share import map_share
from drift.scoring.fast.plan import AGENT
from drift.scoring.fast.sim import simulate_batch
from drift.scoring.metric_cache import MetricCache, Observation
from drift.scoring.reference.comfort import comfort
from drift.scoring.reference.pdm_closed import (
    ACCEL_MAX,
    ACCELERATION_EXPONENT,
    DECEL_MAX,
    EGO_HALF_LENGTH_REAR,
    EGO_HALF_WIDTH_BUFFER,
    FALLBACK_TARGET_VELOCITY,
    HEADWAY_TIME,
    LATERAL_OFFSETS,
    LEADING_AGENT_UPDATE_RATE,
    MIN_GAP_TO_LEAD_AGENT,
    SPEED_LIMIT_FRACTIONS,
    PDMClosedResult,
    proposal_cache,
    ranked_result,
)
from drift.scoring.reference.pdm_forecast import (
    INTERVAL_S,
    NUM_PROPOSAL_POSES,
    NUM_TRAJECTORY_POSES,
    OBSERVATION_SAMPLE_RES,
    Forecast,
    build_forecast,
    detections,
)
from drift.scoring.reference.pdm_path import (
    PATH_MIN_DISTANCE,
    DrivableMap,
    PDMPath,
    ego_footprints,
    parallel_discrete_path,
    route_lane_ids_of,
    starting_lane,
)
from drift.scoring.reference.pdm_score import (
    V1_TTC_LAST_STEP,
    V2_TTC_LAST_STEP,
    score_proposals_v1,
    score_proposals_v2,
)
from drift.scoring.reference.route_correction import dedupe_route

EARLY_POINTS = 32  # polygons_near: points tested before the rest


# --------------------------------------------------------------------------------------------------
# proposals: the IDM unroll of all 15 proposals at once (navsim.md §3.14 step 6)
# --------------------------------------------------------------------------------------------------
class BatchGenerator:
    """``PDMGenerator`` with the 3 paths stepped together; proposal = lateral · 5 + longitudinal.

    The IDM reads the poses only at the leading-agent updates, and there only of the proposals
    with an object ahead: poses are interpolated for those, and for everything at the end of the
    unroll (the same interpolation of the same progress, so the same values). The corridors and
    forecast maps are fixed, so which objects meet each corridor and where their centroids
    project on each path is computed for every update at once."""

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
        self.lateral = np.arange(n) // self.num_lon
        self.row_target = self.target_velocities[np.arange(n) % self.num_lon]
        self.state = np.zeros((n, NUM_TRAJECTORY_POSES + 1, 3))  # x, y, heading
        self.idm = np.zeros((n, NUM_TRAJECTORY_POSES + 1, 2))  # progress, velocity
        self.lead = np.zeros((n, NUM_TRAJECTORY_POSES + 1, 3))  # progress, velocity, rear length
        self.not_collided = ~forecast.collided
        self.lines = np.array([p.linestring for p in paths], dtype=object)
        self.path_length = np.array([p.length for p in paths])
        sizes = np.array([len(p.progress) for p in paths])
        self.path_first = np.cumsum(sizes) - sizes
        self.all_progress = np.concatenate([p.progress for p in paths])
        self.all_states = np.concatenate([p.states for p in paths])
        self.line_length = [float(p.linestring.length) for p in paths]  # free-driving lead
        self.hits: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # per forecast map

    def generate_proposals(self) -> np.ndarray:
        rear = shapely.points(float(self.ego_state[X]), float(self.ego_state[Y]))
        for lateral, path in enumerate(self.paths):
            rows = self.lateral == lateral
            progress = float(path.project(rear))
            self.idm[rows, 0, 0] = progress
            self.idm[rows, 0, 1] = self.ego_state[VX]
            self.state[rows, 0] = path.interpolate(np.array([progress]))[0]
        self._corridor_hits()
        rows = np.arange(len(self.lateral))
        for t in range(1, NUM_PROPOSAL_POSES + 1):
            self.step(rows, t)
        self._fill_states(rows, 1, NUM_PROPOSAL_POSES + 1)
        return self.state

    def extend(self, proposal: int) -> np.ndarray:
        """The proposal stepped on to 50 poses alone (its own lead buffer, as the reference)."""
        rows = np.array([proposal])
        for t in range(NUM_PROPOSAL_POSES + 1, NUM_TRAJECTORY_POSES + 1):
            self.step(rows, t)
        self._fill_states(rows, NUM_PROPOSAL_POSES + 1, NUM_TRAJECTORY_POSES + 1)
        return self.state[proposal]

    def step(self, rows: np.ndarray, t: int) -> None:
        self._update_leading_agents(rows, t)
        self._update_idm(rows, t)

    def _fill_states(self, rows: np.ndarray, start: int, stop: int) -> None:
        steps = stop - start
        flat = np.repeat(rows, steps)
        poses = self._interpolate(flat, self.idm[rows, start:stop, 0].reshape(-1))
        self.state[rows, start:stop] = poses.reshape(len(rows), steps, 3)

    def _interpolate(self, rows: np.ndarray, distances: np.ndarray) -> np.ndarray:
        """:meth:`PDMPath.interpolate` of each row's distance on the row's path, the 3 paths in
        one pass (the same clip, searchsorted and interp1d arithmetic, element by element)."""
        lateral = self.lateral[rows]
        # np.clip's arithmetic: min(max(d, lo), hi), NaN kept
        clipped = np.minimum(np.maximum(distances, PATH_MIN_DISTANCE), self.path_length[lateral])
        hi = np.empty(len(rows), dtype=np.int64)
        for lat in np.unique(lateral):
            sel = lateral == lat
            progress = self.paths[lat].progress
            found = np.searchsorted(progress, clipped[sel])
            hi[sel] = np.minimum(np.maximum(found, 1), len(progress) - 1) + self.path_first[lat]
        lo = hi - 1
        x_lo, x_hi = self.all_progress[lo], self.all_progress[hi]
        y_lo, y_hi = self.all_states[lo], self.all_states[hi]
        with np.errstate(divide="ignore", invalid="ignore"):
            slope = (y_hi - y_lo) / (x_hi - x_lo)[:, None]
            out = slope * (clipped - x_lo)[:, None] + y_lo
        out[..., 2] = wrap_angle(out[..., 2])
        out[np.isnan(out)] = 0.0
        return out

    def _corridor_hits(self) -> None:
        """Per forecast map: (path, object) of the objects meeting each path's corridor (the path
        ahead of the start buffered, as ``_Generator._corridor``; collided objects left out),
        and the progress of each object's centroid on that path."""
        horizon = abs(float(np.max(self.target_velocities))) * NUM_TRAJECTORY_POSES * INTERVAL_S
        ahead = []
        for lateral, path in enumerate(self.paths):
            ego_distance = self.idm[lateral * self.num_lon, 0, 0]
            ahead.append(path.substring(ego_distance, ego_distance + horizon))
        corridors = shapely.buffer(
            np.array(ahead, dtype=object), EGO_HALF_WIDTH_BUFFER, cap_style="square"
        )
        shapely.prepare(corridors)  # faster predicates, the same answers
        maps = self.forecast.maps
        if not maps or len(maps[0]) == 0:
            empty = np.zeros(0, dtype=np.int64)
            self.hits = [(empty, empty, np.zeros(0))] * len(maps)
            return
        geometries = np.stack(maps)  # (maps, objects)
        hits = shapely.intersects(corridors[:, None, None], geometries[None]) & self.not_collided
        lat, m, obj = np.nonzero(hits)
        progress = np.zeros(0)
        if len(obj):
            progress = shapely.line_locate_point(
                self.lines[lat], shapely.centroid(geometries[m, obj])
            )
        order = np.lexsort((obj, lat, m))  # per map: by path, then object index
        lat, m, obj, progress = lat[order], m[order], obj[order], progress[order]
        bounds = np.searchsorted(m, np.arange(len(maps) + 1))
        self.hits = [
            (lat[a:b], obj[a:b], progress[a:b])
            for a, b in zip(bounds[:-1], bounds[1:], strict=True)
        ]

    def _update_leading_agents(self, rows: np.ndarray, t: int) -> None:
        if t % LEADING_AGENT_UPDATE_RATE != 0:
            # quirk: at t = 1 this copies the zero row of t = 0 (lead at progress 0, 1 m gap)
            self.lead[rows, t] = self.lead[rows, t - 1]
            return
        lats = self.lateral[rows]
        ego_progress = self.idm[rows, t - 1, 0]
        nearest, gap, heading = self._nearest_ahead(rows, lats, ego_progress, t)
        lead = np.empty((len(rows), 3))
        buffer = np.zeros(3)  # quirk: one buffer shared by the proposals of a path
        for j in range(len(rows)):
            if j == 0 or lats[j] != lats[j - 1]:
                buffer = np.zeros(3)
            k = int(nearest[j])
            if k >= 0:
                buffer[0] = ego_progress[j] + gap[j]
                if not self.forecast.is_red[k]:
                    buffer[1] = self._lead_velocity(heading[j], k)
            else:  # free driving
                buffer[0] = self.line_length[lats[j]]
                buffer[2] = EGO_HALF_LENGTH_REAR
            lead[j] = buffer
        self.lead[rows, t] = lead

    def _nearest_ahead(
        self, rows: np.ndarray, lats: np.ndarray, ego_progress: np.ndarray, t: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per row the corridor object whose centroid projects ahead of the row's progress and
        that is nearest to the row's footprint at t − 1 (the first in index order on a tie, as
        ``np.argmin``): (object or −1, footprint distance, heading at t − 1)."""
        nearest = np.full(len(rows), -1)
        gap = np.zeros(len(rows))
        heading = np.zeros(len(rows))
        hit_lat, hit_obj, hit_progress = self.hits[t // OBSERVATION_SAMPLE_RES]
        if len(hit_obj) == 0:
            return nearest, gap, heading
        per_lat = np.bincount(hit_lat, minlength=len(self.paths))
        lat_first = np.cumsum(per_lat) - per_lat
        counts = per_lat[lats]
        row = np.repeat(np.arange(len(rows)), counts)
        within = np.arange(len(row)) - np.repeat(np.cumsum(counts) - counts, counts)
        pair = lat_first[lats][row] + within
        ahead = hit_progress[pair] > ego_progress[row]
        row, obj = row[ahead], hit_obj[pair[ahead]]
        if len(row) == 0:
            return nearest, gap, heading
        with_ahead = np.unique(row)
        poses = self._interpolate(rows[with_ahead], self.idm[rows[with_ahead], t - 1, 0])
        heading[with_ahead] = poses[:, 2]
        footprints = np.empty(len(rows), dtype=object)
        footprints[with_ahead] = ego_footprints(poses)
        distances = shapely.distance(footprints[row], self.forecast[t][obj])
        if np.isnan(distances).any():  # np.argmin's NaN rule, row by row
            for j in with_ahead:
                mine = np.flatnonzero(row == j)
                k = mine[int(np.argmin(distances[mine]))]
                nearest[j], gap[j] = obj[k], distances[k]
            return nearest, gap, heading
        order = np.lexsort((np.arange(len(row)), distances, row))
        first = order[np.concatenate([[True], row[order][1:] != row[order][:-1]])]
        nearest[row[first]] = obj[first]
        gap[row[first]] = distances[first]
        return nearest, gap, heading

    def _lead_velocity(self, ego_heading: float, obj: int) -> float:
        """Agent speed projected on the ego heading (detected heading, not flipped); 0 if static."""
        if not self.forecast.is_agent[obj]:
            return 0.0
        relative = float(wrap_angle(self.forecast.heading[obj] - ego_heading))
        return float(np.cos(relative) * self.forecast.speed[obj])

    def _update_idm(self, rows: np.ndarray, t: int) -> None:
        """``BatchIDMPolicy.propagate`` for one 0.1 s step (explicit Euler, v not clamped at 0)."""
        every = len(rows) == len(self.lateral)  # all rows in order: views, no copies
        index = slice(None) if every else rows
        previous, lead = self.idm[index, t - 1], self.lead[index, t]
        x_agent, v_agent = previous[:, 0], previous[:, 1]
        x_lead, v_lead, l_r_lead = lead[:, 0], lead[:, 1], lead[:, 2]
        target = self.row_target if every else self.row_target[rows]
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
        v_dot = np.minimum(np.maximum(v_dot, -DECEL_MAX), ACCEL_MAX)  # np.clip's arithmetic
        self.idm[index, t, 0] = x_agent + INTERVAL_S * v_agent
        self.idm[index, t, 1] = v_agent + INTERVAL_S * v_dot


# --------------------------------------------------------------------------------------------------
# scoring the 15 proposals (navsim.md §3.14 step 7) with the fast kernels
# --------------------------------------------------------------------------------------------------
def polygons_near(dmap: DrivableMap, simulated: np.ndarray) -> np.ndarray:
    """Indices (map order) of the drivable-map polygons that strictly contain an ego corner,
    centre or rear axle of the simulated proposals (the reference's ``_polygons_near``): a point
    strictly inside a polygon is strictly inside its bounding box, so only those points are
    handed to GEOS."""
    points = np.concatenate(
        [
            ego_corners(simulated).reshape(-1, 2),
            ego_centres(simulated).reshape(-1, 2),
            simulated[..., [X, Y]].reshape(-1, 2),
        ]
    )
    if len(dmap.geometries) == 0:
        return np.zeros(0, dtype=np.int64)
    bounds = shapely.bounds(dmap.geometries)  # (G, 4) xmin, ymin, xmax, ymax
    lo, hi = points.min(axis=0), points.max(axis=0)
    maybe = np.flatnonzero(
        (bounds[:, 0] < hi[0])
        & (lo[0] < bounds[:, 2])
        & (bounds[:, 1] < hi[1])
        & (lo[1] < bounds[:, 3])
    )
    b = bounds[maybe][:, None, :]
    x, y = points[None, :, 0], points[None, :, 1]
    inside = (b[..., 0] < x) & (x < b[..., 2]) & (b[..., 1] < y) & (y < b[..., 3])
    keep = []
    for i, mask in zip(maybe, inside, strict=True):
        candidates = points[mask]
        # most polygons met by the proposals contain one of their first points: test those first
        for part in (candidates[:EARLY_POINTS], candidates[EARLY_POINTS:]):
            if len(part) and shapely.contains_xy(dmap.geometries[i], part[:, 0], part[:, 1]).any():
                keep.append(int(i))
                break
    return np.asarray(keep, dtype=np.int64)


def score_proposals(cache: MetricCache, states: np.ndarray) -> tuple[dict, dict]:
    """v1 and v2 metrics and scores of the simulated proposals (P, 41, 11) on the forecast cache:
    :func:`score_proposals_v1` and :func:`score_proposals_v2` (with ``v1=``) computed with the
    fast kernels. A batch they do not cover exactly goes to the reference functions."""
    try:
        return _score_fast(cache, states)
    except Fallback:
        v1 = score_proposals_v1(cache, states)
        return v1, score_proposals_v2(cache, states, v1=v1)


def _score_fast(cache: MetricCache, states: np.ndarray) -> tuple[dict, dict]:
    P, T = states.shape[:2]
    pscene = np.zeros(P, dtype=np.int64)
    role = np.full(P, AGENT, dtype=np.int64)
    corners = ego_corners(states)
    centres = ego_centres(states)
    ego_box = boxes(corners)
    speed = np.hypot(states[..., VX], states[..., VY])
    observations: list[Observation] = [cache.observation]
    # PDM-Closed scores on the forecast as it is: no log-replay removal (pdm_score._v2_metrics)
    obs = observation_boxes(observations, cache.ego_state[None], False)
    nc_p, nc_t, nc_b = nc_candidates(obs, corners, ego_box, pscene)
    tt_p, tt_t, tt_k, tt_b = ttc_candidates(
        obs, states, speed, corners, ego_box, role, pscene, V1_TTC_LAST_STEP
    )
    hit_pt = np.unique(np.concatenate([nc_p * T + nc_t, tt_p * T + tt_t]))
    # v2=True adds the centre-in-intersection flags; every proposal is an AGENT, so DDC's
    # oncoming flags are computed for all of them in both versions
    areas = ego_areas(build_maps([cache]), states, corners, centres, role, pscene, True, hit_pt)
    nc, collision_idx = resolve_nc(
        observations, obs, states, corners, speed, areas.non_drivable, areas.multiple_lanes,
        nc_p, nc_t, nc_b, P,
    )  # fmt: skip
    ttc, ttc_idx = resolve_ttc(
        obs, states, areas.non_drivable, areas.multiple_lanes, areas.rear_in_box,
        tt_p, tt_t, tt_k, tt_b, P,
    )  # fmt: skip
    dac = (~areas.non_drivable.any(axis=1)).astype(float)
    step_len = np.linalg.norm(np.diff(centres, axis=1), axis=-1)
    d = np.concatenate([np.zeros((P, 1)), step_len], axis=1)
    d = np.where(areas.oncoming, d, 0.0)
    lines = centerlines([cache])
    start_end = shapely.points(centres[:, [0, -1]].reshape(-1, 2))
    projected = shapely.line_locate_point(np.repeat(lines[pscene], 2), start_end).reshape(P, 2)
    raw = np.maximum(0.0, projected[:, 1] - projected[:, 0])
    comfort_values, uncertain = comfort_batch(states, "v1")
    if uncertain.any():  # within rounding noise of a bound: the reference's own batch
        comfort_values[uncertain] = comfort(states, "v1")[uncertain]
    # ---- v1 (score_proposals_v1)
    multiplier = nc * dac
    masked = raw * multiplier
    v1 = {
        "no_at_fault_collisions": nc,
        "drivable_area_compliance": dac,
        "driving_direction_compliance": ddc_batch(d),
        "ego_progress": ep_v1(masked, masked.max(), multiplier),
        "time_to_collision_within_bound": ttc,
        "comfort": comfort_values,
    }
    v1["score"] = v1_score(v1)
    v1["raw_progress_m"] = raw
    v1["collision_time_idx"] = collision_idx
    v1["ttc_time_idx"] = ttc_idx
    # ---- v2 (score_proposals_v2 with v1's areas, NC, TTC and raw progress)
    ttc_idx2 = np.where(ttc_idx <= V2_TTC_LAST_STEP, ttc_idx, -1)
    _, scene_start, scene_count = csr(pscene, 1)
    v2 = {
        "no_at_fault_collisions": nc,
        "drivable_area_compliance": dac.copy(),
        "driving_direction_compliance": ddc_batch(np.where(areas.centre_in_box, 0.0, d)),
        "traffic_light_compliance": traffic_lights(
            observations, ego_box, corners, scene_start, scene_count, T
        ),
        "time_to_collision_within_bound": np.where(ttc_idx2 >= 0, 0.0, 1.0),
        "lane_keeping": lane_keeping_batch(lines, pscene, centres, areas.centre_in_box),
        "history_comfort": np.ones(P),  # HEAD's PDM-Closed scorer has no history (HC = 1)
        "_raw": raw,
        "_collision_idx": collision_idx,
        "_ttc_idx": ttc_idx2,
    }
    v2["ego_progress"] = ep_v2(raw, (raw * v2_multiplier(v2)).max())
    v2["score"] = v2_proposal_scores(v2)
    return v1, v2


# --------------------------------------------------------------------------------------------------
# PDM-Closed
# --------------------------------------------------------------------------------------------------
def pdm_closed_fast(
    layers: MapLayers,
    ego_state: np.ndarray,
    time_us: int,
    route_roadblock_ids: list[str],
    observation: Observation | Sequence[Mapping[str, Any]],
    red_connectors: Sequence[str],
) -> PDMClosedResult:
    """:func:`drift.scoring.reference.pdm_closed.pdm_closed` (same arguments, same result fields;
    ``debug`` the reference's but for forecast_tokens and collided)."""
    ego_state = np.asarray(ego_state, dtype=np.float64)
    # 1. route correction
    share = map_share(layers)  # map work shared between the scenes on this map
    route_ids = dedupe_route(layers, share.correct_route(ego_state, route_roadblock_ids))
    route_lanes = route_lane_ids_of(layers, route_ids)
    # 2. drivable map around the ego centre
    dmap = share.drivable_map(ego_state)
    # 5. forecast
    forecast = build_forecast(
        layers, ego_state, detections(observation), red_connectors, route_lanes
    )
    # 3.–4. starting lane, centerline and the two lateral offsets
    start = starting_lane(layers, ego_state, route_lanes, dmap)
    discrete, centerline_lanes = share.centerline(route_ids, route_lanes, start)
    centerline = PDMPath(discrete)
    paths = [centerline] + [PDMPath(parallel_discrete_path(discrete, o)) for o in LATERAL_OFFSETS]
    # 6. IDM unroll of the 15 proposals, all together
    generator = BatchGenerator(
        paths, forecast, ego_state, float(layers.lanes[start].speed_limit_mps)
    )
    proposals = generator.generate_proposals()
    # 7. simulate, score on the forecast, choose (first maximum), extend
    references = np.zeros((len(proposals), NUM_PROPOSAL_POSES + 1, STATE_SIZE))
    references[..., :3] = proposals[:, : NUM_PROPOSAL_POSES + 1]
    initial = np.broadcast_to(ego_state, (len(references), STATE_SIZE))
    simulated = simulate_batch(references, initial, "pinv")  # bit-identical to the reference
    near = polygons_near(dmap, simulated)
    cache = proposal_cache(time_us, ego_state, forecast, dmap, near, route_lanes, centerline)
    metrics, metrics_v2 = score_proposals(cache, simulated)
    return ranked_result(
        generator, cache, metrics, metrics_v2, proposals, simulated, route_ids, start,
        centerline_lanes,
    )  # fmt: skip


__all__ = ["BatchGenerator", "pdm_closed_fast", "polygons_near", "score_proposals"]
