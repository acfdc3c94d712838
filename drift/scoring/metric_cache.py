"""What the scorer reads per scene: NAVSIM's metric cache (navsim.md §3.5), built by our code.

:func:`from_scene` computes it from a scene-cache record (2 Hz boxes → 10 Hz observation, the
drivable map in NAVSIM's order, PDM-Closed's reference); :func:`from_golden` reads the same
fields from the official metric-cache block of a golden file, so the scorer can be checked in
isolation against NAVSIM's own intermediate data.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drift.data.geometry import box_corners, wrap_angle
from drift.data.map import (
    CARPARK_AREA,
    INTERSECTION,
    LANE,
    LANE_CONNECTOR,
    ROADBLOCK,
    ROADBLOCK_CONNECTOR,
    MapLayers,
)
from drift.scoring.constants import (
    ANGULAR_ACCELERATION,
    ANGULAR_VELOCITY,
    AX,
    AY,
    HEADING,
    REAR_AXLE_TO_CENTER,
    STATE_SIZE,
    STEERING_ANGLE,
    STEERING_RATE,
    VX,
    VY,
    X,
    Y,
)

AGENT_CLASSES = ("vehicle", "pedestrian", "bicycle")  # navsim.md §1.6: nuPlan AGENT_TYPES
RED_LIGHT_PREFIX = "red_light_"  # navsim.md §4.1: red-light tokens
V1_OBSERVATION_FRAMES = 11  # navsim.md §3.5: 2 Hz frames 0 … 5.0 s → 51 maps
V2_OBSERVATION_FRAMES = 9  # navsim.md §3.5: 0 … 4.0 s → 41 maps
# scene.extras keys of PDM-Closed's reference trajectory per version: NAVSIM v1.1's metric cache
# ranks its 15 proposals with the v1 scorer, HEAD's with the v2 one (navsim.md §3.14 step 7, §4.1)
PDM_STATES_KEY = {"v1": "pdm_states", "v2": "pdm_states_v2"}


@dataclass
class Observation:
    """Boxes per 10 Hz step; type, agent flag, heading and speed of each track's first sighting."""

    tokens: list[str]  # (T,) track tokens
    types: list[str]  # (T,) class names of the first sighting
    is_agent: np.ndarray  # (T,) bool
    first_heading: np.ndarray  # (T,)
    first_speed: np.ndarray  # (T,) hypot of the first sighting's velocity (0 for static objects)
    steps: list[tuple[np.ndarray, np.ndarray]]  # per step: (track indices (n,), corners (n, 4, 2))
    red_lights: list[tuple[list[str], list[np.ndarray]]] = field(
        default_factory=list
    )  # v2, per step

    @property
    def num_steps(self) -> int:
        return len(self.steps)


@dataclass
class MetricCache:
    token: str
    time_us: int
    ego_state: np.ndarray  # (11,) rear-axle state at t = 0 (navsim.md §3.3 state vector)
    observation: Observation
    map_ids: list[str]  # drivable-map polygons in NAVSIM's order (navsim.md §2)
    map_types: list[str]
    map_polygons: list[np.ndarray]  # (P_i, 2) each
    route_lane_ids: list[str]  # after route correction
    centerline: np.ndarray  # (K, 3) PDM-Closed centerline x, y, unwrapped heading
    pdm_times_us: np.ndarray  # (51,) int64
    pdm_states: np.ndarray  # (51, 11) PDM-Closed trajectory (velocities 0, navsim.md §3.14 step 7)
    past_times_us: np.ndarray | None = None  # (4,) v2: human ego states at −1.5 … 0 s
    past_states: np.ndarray | None = None  # (4, 11)
    human_trajectory: np.ndarray | None = None  # (8, 3) local, for the v2 human filter
    log_name: str = ""


def ego_state_vector(
    rear_axle,
    velocity,
    acceleration,
    steering=0.0,
    steering_rate=0.0,
    angular_velocity=0.0,
    angular_acceleration=0.0,
) -> np.ndarray:  # noqa: ANN001
    state = np.zeros(STATE_SIZE)
    state[[X, Y, HEADING]] = rear_axle
    state[[VX, VY]] = velocity
    state[[AX, AY]] = acceleration
    state[STEERING_ANGLE], state[STEERING_RATE] = steering, steering_rate
    state[ANGULAR_VELOCITY], state[ANGULAR_ACCELERATION] = angular_velocity, angular_acceleration
    return state


def _state_from_json(entry: dict) -> np.ndarray:
    return ego_state_vector(
        entry["rear_axle"],
        entry["rear_axle_velocity_2d"],
        entry["rear_axle_acceleration_2d"],
        entry["tire_steering_angle"],
        entry["tire_steering_rate"],
        entry["angular_velocity"],
        entry["angular_acceleration"],
    )


def observation_from_tracks(
    per_step: list[list[dict]], red_lights: list | None = None
) -> Observation:
    """Per 10 Hz step a list of boxes {token, type, is_agent, x, y, heading, length, width, vx, vy}."""
    index: dict[str, int] = {}
    tokens, types, is_agent, first_heading, first_speed = [], [], [], [], []
    step_ids, rows = [], []
    for boxes in per_step:
        ids = []
        for box in boxes:
            if box["token"] not in index:  # navsim.md §3.5: unique_objects = first occurrence
                index[box["token"]] = len(tokens)
                tokens.append(box["token"])
                types.append(box["type"])
                is_agent.append(bool(box["is_agent"]))
                first_heading.append(box["heading"])
                vx, vy = box.get("vx") or 0.0, box.get("vy") or 0.0
                first_speed.append(float(np.hypot(vx, vy)) if box["is_agent"] else 0.0)
            ids.append(index[box["token"]])
        rows.extend([b["x"], b["y"], b["heading"], b["length"], b["width"]] for b in boxes)
        step_ids.append(np.asarray(ids, dtype=np.int64))
    # the corners of every step in one call (box_corners is elementwise: the same values)
    corners = box_corners(np.array(rows, dtype=np.float64).reshape(-1, 5))
    ends = np.cumsum([len(ids) for ids in step_ids])
    steps = [
        (ids, corners[end - len(ids) : end] if len(ids) else np.zeros((0, 4, 2)))
        for ids, end in zip(step_ids, ends, strict=True)
    ]
    return Observation(
        tokens,
        types,
        np.asarray(is_agent, dtype=bool),
        np.asarray(first_heading, dtype=float),
        np.asarray(first_speed, dtype=float),
        steps,
        red_lights or [],
    )


def from_golden(scene: dict, version: str = "v1", prev: bool = False) -> MetricCache:
    """The official metric-cache block of a golden scene (oracle README §5) as a MetricCache."""
    block = scene["metric_cache_prev" if prev else "metric_cache"]
    red = None
    if version == "v2":
        red = [
            ([tok for tok, _ in step], [np.asarray(poly) for _, poly in step])
            for step in block["observation_red_lights"]
        ]
    observation = observation_from_tracks(block["observation_10hz_tracks"], red)
    drivable = block["drivable_area_map"]
    pdm = block["pdm_closed_trajectory"]
    past = block.get("past_human_trajectory")
    return MetricCache(
        token=scene.get("token_prev" if prev else "token_now", scene["name"]),
        time_us=int(block["ego_state"]["time_us"]),
        ego_state=_state_from_json(block["ego_state"]),
        observation=observation,
        map_ids=[d["token"] for d in drivable],
        map_types=[d["type"] for d in drivable],
        map_polygons=[np.asarray(d["polygon"], dtype=float) for d in drivable],
        route_lane_ids=list(block["route_lane_ids"]),
        centerline=np.asarray(block["centerline"], dtype=float),
        pdm_times_us=np.array([p["time_us"] for p in pdm], dtype=np.int64),
        pdm_states=np.stack([_state_from_json(p) for p in pdm]),
        past_times_us=np.array([p["time_us"] for p in past], dtype=np.int64) if past else None,
        past_states=np.stack([_state_from_json(p) for p in past]) if past else None,
        human_trajectory=np.asarray(block["human_trajectory"], dtype=float)
        if block.get("human_trajectory")
        else None,
    )


# ---- from the project's own scene cache ------------------------------------------------------
def drivable_map(
    layers: MapLayers, ego_centre: np.ndarray, radius: float = 100.0
) -> tuple[list, list, list]:
    """NAVSIM's PDMDrivableMap order (navsim.md §2): roadblocks; interior lanes of each roadblock
    and interior connectors of each roadblock connector; intersections; carparks."""
    patch = layers.patch(ego_centre, radius)
    ids, types, polygons = [], [], []
    blocks = [rb for rb in patch.roadblocks.values() if rb.layer == ROADBLOCK]
    connectors = [rb for rb in patch.roadblocks.values() if rb.layer == ROADBLOCK_CONNECTOR]
    for rb in blocks:
        ids.append(rb.id), types.append(ROADBLOCK), polygons.append(rb.polygon)
    for rb in blocks + connectors:
        for lane_id in rb.lane_ids:
            lane = layers.lanes[lane_id]
            ids.append(lane.id), types.append(LANE if lane.layer == LANE else LANE_CONNECTOR)
            polygons.append(lane.polygon)
    for layer in (INTERSECTION, CARPARK_AREA):
        for area in patch.areas_of(layer):
            ids.append(area.id), types.append(layer), polygons.append(area.polygon)
    return ids, types, polygons


def _linear(x: np.ndarray, y: np.ndarray, x_new: np.ndarray) -> np.ndarray:
    """``scipy.interpolate.interp1d(x, y, axis=0)(x_new)`` for sorted x and x_new within
    [x[0], x[-1]], its arithmetic inlined (searchsorted left, indices clipped to [1, n − 1],
    slope·(x − x_lo) + y_lo): the same floats without building the interpolator per track."""
    hi = np.searchsorted(x, x_new).clip(1, len(x) - 1)
    lo = hi - 1
    slope = (y[hi] - y[lo]) / (x[hi] - x[lo])[:, None]
    return slope * (x_new - x[lo])[:, None] + y[lo]


def interpolate_tracks(
    frames: list[list[dict]], num_steps: int, step_s: float = 0.1
) -> list[list[dict]]:
    """navsim.md §3.5 GT interpolation: 2 Hz frames → 10 Hz; heading unwrapped and interpolated
    linearly; a track exists only within [first, last] seen; a track seen in one frame only is
    copied into every step; size and metadata from the first observation."""
    per_track: dict[str, list[tuple[float, dict]]] = {}
    for f, boxes in enumerate(frames):
        for box in boxes:
            per_track.setdefault(box["token"], []).append((f * 0.5, box))
    times = np.arange(num_steps) * step_s
    out: list[list[dict]] = [[] for _ in range(num_steps)]
    for seen in per_track.values():
        first = seen[0][1]
        if len(seen) == 1:
            for step in out:
                step.append(dict(first))
            continue
        t = np.array([s[0] for s in seen])
        values = np.array(
            [
                [b["x"], b["y"], b["heading"], b.get("vx") or 0.0, b.get("vy") or 0.0]
                for _, b in seen
            ]
        )
        values[:, 2] = np.unwrap(values[:, 2])
        inside = (times >= t[0] - 1e-9) & (times <= t[-1] + 1e-9)
        sampled = _linear(t, values, np.clip(times[inside], t[0], t[-1]))
        for k, row in zip(np.flatnonzero(inside), sampled, strict=True):
            box = dict(first)
            box.update(x=row[0], y=row[1], heading=float(wrap_angle(row[2])), vx=row[3], vy=row[4])
            out[k].append(box)
    return out


def centre_of(rear_axle: np.ndarray) -> np.ndarray:
    """Footprint centre of a rear-axle pose (navsim.md §3.4: 1.461 m ahead)."""
    return rear_axle[:2] + REAR_AXLE_TO_CENTER * np.array(
        [np.cos(rear_axle[2]), np.sin(rear_axle[2])]
    )


def box_dict(token: str, kind: int, box: np.ndarray, velocity: np.ndarray) -> dict:
    """One box as :func:`observation_from_tracks` takes it; velocity for agents only."""
    from drift.data.scene import AGENT_TYPES

    name = AGENT_TYPES[int(kind)]
    agent = name in AGENT_CLASSES
    return {
        "token": token,
        "type": name,
        "is_agent": agent,
        "x": float(box[0]),
        "y": float(box[1]),
        "heading": float(box[2]),
        "length": float(box[3]),
        "width": float(box[4]),
        "vx": float(velocity[0]) if agent else None,
        "vy": float(velocity[1]) if agent else None,
    }


def frame_boxes(scene, frame: int) -> list[dict]:  # noqa: ANN001 (Scene)
    boxes, velocities, types, tracks = scene.agents_at(frame)
    return [
        box_dict(scene.agent_tokens[int(track)], kind, box, velocity)
        for box, velocity, kind, track in zip(boxes, velocities, types, tracks, strict=True)
    ]


def red_light_steps(
    scene, layers: MapLayers, num_steps: int
) -> list[tuple[list[str], list[np.ndarray]]]:  # noqa: ANN001
    """navsim.md §4.1: per 10 Hz step, the red on-route (uncorrected route) lane connectors, each
    2 Hz frame's status held for 5 steps."""
    from drift.data.scene import CURRENT_STATE, TL_RED

    route = set(scene.route_lane_ids)
    out = []
    for step in range(num_steps):
        frame_state = CURRENT_STATE + 5 * (step // 5)  # the 2 Hz frame's state index
        reds = [
            cid
            for cid, state in zip(scene.tl_connector_ids, scene.tl_state[frame_state], strict=True)
            if state == TL_RED and cid in route and cid in layers.lanes
        ]
        out.append(
            (
                [f"{RED_LIGHT_PREFIX}{cid}" for cid in reds],
                [layers.lanes[cid].polygon for cid in reds],
            )
        )
    return out


def _pdm_reference(scene, version: str) -> np.ndarray:  # noqa: ANN001 (Scene)
    """The version's PDM-Closed reference from ``scene.extras`` (PDM_STATES_KEY), refused in one
    line when the cache lacks it: never the other version's reference in its place."""
    from drift.errors import CacheError

    extras = scene.extras
    if PDM_STATES_KEY["v1"] not in extras and PDM_STATES_KEY["v2"] not in extras:
        raise CacheError(
            f"scene {scene.token}: no PDM-Closed fields in the cache (built without the metric "
            "cache, e.g. a training split); score a split built with data.curation.metric_cache"
        )
    if PDM_STATES_KEY[version] not in extras:
        raise CacheError(
            f"scene {scene.token}: the cache holds no {version}-ranked PDM-Closed reference "
            f"('{PDM_STATES_KEY[version]}'; caches built before EPDMS had its own reference hold "
            "only v1's); rebuild the cache with drift-data build to score this version"
        )
    return np.asarray(extras[PDM_STATES_KEY[version]], dtype=float)


def from_scene(scene, layers: MapLayers, version: str = "v1") -> MetricCache:  # noqa: ANN001 (Scene)
    """The metric cache of one scene-cache record (navsim.md §3.5); PDM-Closed's fields come from
    ``scene.extras`` (written at build time), the rest is computed here. The reference trajectory
    is the version's own: ``pdm_states`` (v1-ranked) for v1, ``pdm_states_v2`` (v2-ranked) for v2
    (navsim.md §4.1)."""
    from drift.data.scene import CURRENT_FRAME, NUM_HISTORY_FRAMES

    reference = _pdm_reference(scene, version)
    n_frames = V1_OBSERVATION_FRAMES if version == "v1" else V2_OBSERVATION_FRAMES
    frames = [frame_boxes(scene, CURRENT_FRAME + k) for k in range(n_frames)]
    num_steps = 5 * (n_frames - 1) + 1
    observation = observation_from_tracks(interpolate_tracks(frames, num_steps))
    if version == "v2":
        observation.red_lights = red_light_steps(scene, layers, num_steps)
    ego = ego_state_vector(
        scene.ego_pose, scene.ego_velocity[CURRENT_FRAME], scene.ego_acceleration[CURRENT_FRAME]
    )
    ids, types, polygons = drivable_map(layers, centre_of(scene.ego_pose))
    extras = scene.extras
    past_times = scene.timestamp_us + (np.arange(NUM_HISTORY_FRAMES) - CURRENT_FRAME) * 500_000
    past = np.stack(
        [
            ego_state_vector(scene.ego_poses[f], scene.ego_velocity[f], scene.ego_acceleration[f])
            for f in range(NUM_HISTORY_FRAMES)
        ]
    )
    return MetricCache(
        token=scene.token,
        time_us=int(scene.timestamp_us),
        ego_state=ego,
        observation=observation,
        map_ids=ids,
        map_types=types,
        map_polygons=polygons,
        route_lane_ids=list(extras["pdm_route_lane_ids"]),
        centerline=np.asarray(extras["pdm_centerline"], dtype=float),
        pdm_times_us=scene.timestamp_us + np.arange(len(reference), dtype=np.int64) * 100_000,
        pdm_states=reference,
        past_times_us=past_times.astype(np.int64),
        past_states=past,
        human_trajectory=scene.human_trajectory().astype(np.float64),
        log_name=scene.log_name,
    )
