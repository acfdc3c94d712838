"""PDM-Closed's forecast of the other road users (navsim.md §3.14 step 5; PDMObservation).

The **current** detections (t = 0) within 100 m of the ego centre, nearest 50 vehicles / 25
pedestrians / 10 bicycles / 50 static objects, agents moved at constant velocity along their
(possibly flipped) heading, static objects fixed, red on-route lane connectors as obstacles; 26
maps at 0.2 s, indexed by t // 2.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely
from shapely.geometry import Polygon

from drift.data.geometry import wrap_angle
from drift.data.map import MapLayers
from drift.scoring.metric_cache import Observation
from drift.scoring.reference.pdm_path import MAP_RADIUS_M, box_rings, ego_centre, ego_footprint

NUM_PROPOSAL_POSES = 40  # navsim.md §3.14: proposal sampling 40 @ 0.1 s
NUM_TRAJECTORY_POSES = 50  # navsim.md §3.14: trajectory sampling extended to 50 @ 0.1 s
INTERVAL_S = 0.1  # navsim.md §3.14: interval_length
INTERVAL_US = int(INTERVAL_S * 1e6)  # nuPlan TimePoint(int(interval * 1e6))
OBSERVATION_SAMPLE_RES = 2  # navsim.md §3.14 step 5: forecast every 0.2 s, maps indexed t // 2
MAX_DYNAMIC_OBJECTS = {"vehicle": 50, "pedestrian": 25, "bicycle": 10}  # navsim.md §3.14 step 5
MAX_STATIC_OBJECTS = 50  # navsim.md §3.14 step 5
RED_LIGHT_TOKEN = "red_light"  # navsim.md §4.1 / PDMObservation: red-light tokens "red_light_<id>"
# navsim.md §3.14 step 5: PDMObservation._observation_samples = 50 (40 + 10 is not > 50) → 26 maps
OBSERVATION_SAMPLES = max(NUM_PROPOSAL_POSES + int(1 / INTERVAL_S), NUM_TRAJECTORY_POSES)


# --------------------------------------------------------------------------------------------------
# forecast (navsim.md §3.14 step 5, ``PDMObservation.update`` + ``PDMObjectManager``)
# --------------------------------------------------------------------------------------------------
@dataclass
class Forecast:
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


def detections(observation: Observation | Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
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
        # box_corners order (CORNER_ORDER): front-left, rear-left, rear-right, front-right; the
        # centre is summed FL, FR, RR, RL as c.mean(axis=0) did in the old corner order (same bits)
        centre = (((c[0] + c[3]) + c[2]) + c[1]) / 4
        length = float(np.linalg.norm(c[0] - c[1]))
        width = float(np.linalg.norm(c[0] - c[3]))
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
) -> Forecast:
    centre = ego_centre(ego_state)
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
    length = np.array([b["length"] for b in boxes], dtype=np.float64)
    width = np.array([b["width"] for b in boxes], dtype=np.float64)
    vx = np.array([b.get("vx") or 0.0 for b in boxes], dtype=np.float64)
    vy = np.array([b.get("vy") or 0.0 for b in boxes], dtype=np.float64)
    is_agent = np.arange(num_boxes) >= num_static
    speed = np.where(is_agent, np.hypot(vx, vy), 0.0)  # StateVector2D.magnitude
    # an agent drives forward when its heading is within ±90° of its velocity direction; otherwise
    # it is moved along heading + π (its box is not rotated)
    forward = np.abs(wrap_angle(heading - np.arctan2(vy, vx))) < np.pi / 2
    track_heading = np.where(forward, heading, wrap_angle(heading + np.pi))
    dxy = np.stack([np.cos(track_heading) * speed, np.sin(track_heading) * speed], axis=-1)
    dxy[~is_agent] = 0.0
    coords0 = (
        box_rings(np.stack([x, y, heading, length, width], axis=-1))
        if num_boxes
        else np.zeros((0, 5, 2))
    )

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
    ego = ego_footprint(ego_state)
    collided = np.zeros(n, dtype=bool)
    if n:
        hits = shapely.intersects(ego, maps[0])
        within = np.array([ego.within(p) for p in maps[0][num_boxes:]], dtype=bool)
        collided[:num_boxes] = hits[:num_boxes]
        collided[num_boxes:] = hits[num_boxes:] & within
    is_red = np.arange(n) >= num_boxes
    return Forecast(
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
    forecast: Forecast, num_steps: int = OBSERVATION_SAMPLES + OBSERVATION_SAMPLE_RES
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
