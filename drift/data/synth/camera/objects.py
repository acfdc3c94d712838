"""Agents (vehicles, pedestrians, bicycles, static objects) and traffic-light signals as parts."""

from __future__ import annotations

import numpy as np

from drift.data.map import Lane, MapLayers
from drift.data.scene import AGENT_TYPES
from drift.data.synth.camera.markings import marking_lanes
from drift.data.synth.camera.parts import FRONT, LEFT, REAR, RIGHT, SIDES, Parts
from drift.data.synth.camera.style import (
    BARRIER_ORANGE,
    CAR_PALETTE,
    CONE_ORANGE,
    FAR_M,
    GLASS,
    HEAD_LIGHT,
    NEAR_M,
    OBJECT_GREY,
    POLE_GREY,
    SHIRTS,
    SIGNAL_ARM_Z,
    SIGNAL_HEAD_Z,
    SIGNAL_HOUSING,
    SKIN,
    STRIPE_WHITE,
    TAIL_LIGHT,
    TROUSERS,
    TYRE,
)
from drift.data.synth.camera.view import View

_TYPE_INDEX = {name: i for i, name in enumerate(AGENT_TYPES)}
_VEHICLE = _TYPE_INDEX["vehicle"]
_PEDESTRIAN = _TYPE_INDEX["pedestrian"]
_BICYCLE = _TYPE_INDEX["bicycle"]
_CONE = _TYPE_INDEX["traffic_cone"]
_BARRIER = _TYPE_INDEX["barrier"]
_CZONE = _TYPE_INDEX["czone_sign"]


# ---- agents ----------------------------------------------------------------------------------
def _pick(palette: np.ndarray, key: int, salt: int = 0) -> tuple:
    """Deterministic palette entry from an integer id (Knuth multiplicative hash)."""
    hashed = ((int(key) + 0x9E37 * salt) * 2654435761) & 0xFFFFFFFF
    return tuple(palette[(hashed >> 11) % len(palette)])


def _lights(parts: Parts, body: int, b: tuple, inset: float = 0.04, size: float = 0.17) -> None:
    for a in ((inset, inset + size), (1 - inset - size, 1 - inset)):
        parts.decal(body, REAR, a, b, TAIL_LIGHT, emissive=True)
        parts.decal(body, FRONT, a, b, HEAD_LIGHT, emissive=True)


def _vehicle_parts(parts: Parts, obj: int, box: np.ndarray, colour: tuple) -> None:
    x, y, h, length, width, height = (float(v) for v in box[:6])
    hl, hw = 0.5 * length, 0.5 * width
    height = max(height, 0.5)
    wheels = min(0.32, 0.2 * height)
    if length > 6.5 or height > 2.6:  # truck / bus: one tall body over the wheels
        parts.add(obj, x, y, h, hl * 0.95, hw * 0.9, 0.0, wheels, TYRE)
        body = parts.add(obj, x, y, h, hl, hw, wheels, height, colour)
        parts.decal(body, FRONT, (0.05, 0.95), (0.5, 0.92), GLASS)
        if length > 9.5:  # bus: a band of side windows
            for face in (LEFT, RIGHT):
                parts.decal(body, face, (0.03, 0.97), (0.5, 0.9), GLASS)
            parts.decal(body, REAR, (0.1, 0.9), (0.6, 0.9), GLASS)
        _lights(parts, body, (0.08, 0.18), 0.03, 0.1)
        return
    belt = wheels + 0.45 * (height - wheels)
    parts.add(obj, x, y, h, hl * 0.9, hw * 0.88, 0.0, wheels, TYRE)
    body = parts.add(obj, x, y, h, hl, hw, wheels, belt, colour)
    _lights(parts, body, (0.5, 0.85))
    cabin = parts.add(
        obj, x, y, h, hl * 0.56, hw * 0.94, belt, height, colour, colour,
        hl1=hl * 0.38, hw1=hw * 0.8, dx1=-0.06 * length,
    )  # fmt: skip
    for face in SIDES:
        parts.decal(cabin, face, (0.08, 0.92), (0.1, 0.88), GLASS)


def _person_parts(parts: Parts, obj: int, box: np.ndarray, key: int, bicycle: bool) -> None:
    x, y, h, length, width, height = (float(v) for v in box[:6])
    height = max(height, 0.8)
    shirt, trousers, skin = _pick(SHIRTS, key), _pick(TROUSERS, key, 1), _pick(SKIN, key, 2)
    depth, breadth = min(0.5 * length, 0.15), min(0.5 * width, 0.23)
    if bicycle:  # a thin dark bike (wheels and frame) under a rider
        parts.add(obj, x, y, h, 0.48 * length, 0.03, 0.0, 0.4 * height, TYRE)
        parts.add(obj, x, y, h, depth * 0.7, breadth * 0.7, 0.38 * height, 0.55 * height, trousers)
        parts.add(obj, x, y, h, depth, breadth, 0.55 * height, 0.86 * height, shirt)
    else:
        parts.add(obj, x, y, h, depth * 0.8, breadth * 0.8, 0.0, 0.5 * height, trousers)
        parts.add(obj, x, y, h, depth, breadth, 0.5 * height, 0.86 * height, shirt)
    head = min(0.11, 0.07 * height)
    parts.add(obj, x, y, h, head, head, 0.87 * height, height, skin)


def _static_parts(parts: Parts, obj: int, box: np.ndarray, kind: int) -> None:
    x, y, h, length, width, height = (float(v) for v in box[:6])
    hl, hw, height = 0.5 * length, 0.5 * width, max(height, 0.1)
    if kind == _CONE:
        cone = parts.add(
            obj, x, y, h, hl, hw, 0.0, height, CONE_ORANGE, hl1=0.15 * hl, hw1=0.15 * hw
        )
        for face in SIDES:
            parts.decal(cone, face, (0.0, 1.0), (0.45, 0.65), STRIPE_WHITE)
    elif kind in (_BARRIER, _CZONE):
        barrier = parts.add(obj, x, y, h, hl, hw, 0.0, height, BARRIER_ORANGE)
        for face in SIDES:
            parts.decal(barrier, face, (0.0, 1.0), (0.55, 0.8), STRIPE_WHITE)
    else:
        parts.add(obj, x, y, h, hl, hw, 0.0, height, OBJECT_GREY)


# ---- traffic lights --------------------------------------------------------------------------
def _lane_ends(map_patch: MapLayers) -> tuple[list[Lane], np.ndarray]:
    """LANE objects and their centerline end points (K, 2), where signals stand."""
    lanes = marking_lanes(map_patch)
    ends = np.array([ln.centerline[-1, :2] for ln in lanes], dtype=np.float64).reshape(-1, 2)
    return lanes, ends


def _signal_geometry(
    map_patch: MapLayers, lane_ends: tuple[list[Lane], np.ndarray], xy: np.ndarray
) -> tuple[float, float, float] | None:
    """(facing heading, pole offset to the right, lane width) from the lane ending at a signal.

    None when no LANE ends within 3 m of the signal.
    """
    lanes, ends = lane_ends
    if not lanes:
        return None
    dist = np.hypot(ends[:, 0] - xy[0], ends[:, 1] - xy[1])
    best = lanes[int(np.argmin(dist))]
    if dist.min() > 3.0:
        return None
    tail = np.asarray(best.centerline[-2:, :2], dtype=np.float64)
    heading = float(np.arctan2(tail[1, 1] - tail[0, 1], tail[1, 0] - tail[0, 0]))
    offset, lane, seen = 0.5 * best.width, best, {best.id}
    while lane.right_neighbor and lane.right_neighbor in map_patch.lanes:
        lane = map_patch.lanes[lane.right_neighbor]
        if lane.id in seen:
            break
        seen.add(lane.id)
        offset += lane.width
    return heading + np.pi, offset + 0.6, float(best.width)


def signal_layout(
    map_patch: MapLayers, signals: np.ndarray
) -> list[tuple[np.ndarray, int, tuple[float, float, float] | None]]:
    """Per signal: (global xy, state, lane geometry or None)."""
    sig = np.asarray(signals, dtype=np.float64).reshape(-1, 3)
    if not len(sig):
        return []
    lane_ends = _lane_ends(map_patch)
    return [(s[:2].copy(), int(s[2]), _signal_geometry(map_patch, lane_ends, s[:2])) for s in sig]


def stop_lines(signals: list) -> list[np.ndarray]:
    """A 0.4 m white bar across the lane just before each signal (global (4, 2) quads)."""
    quads = []
    for xy, _, geometry in signals:
        if geometry is None:
            continue
        facing, _, width = geometry
        along = -np.array([np.cos(facing), np.sin(facing)])  # driving direction
        across = np.array([-along[1], along[0]]) * 0.5 * width
        a, b = xy - 0.45 * along, xy - 0.05 * along
        quads.append(np.array([a - across, b - across, b + across, a + across]))
    return quads


def _signal_parts(
    parts: Parts,
    obj: int,
    view: View,
    xy: np.ndarray,
    state: int,
    geometry: tuple[float, float, float] | None,
) -> None:
    """Pole (at the roadside when the signal's lane is known), arm and a head over the lane."""
    if geometry is None:  # no lane found: face the camera, pole under the head
        cam_xy = np.asarray(view.ego_pose[:2], dtype=np.float64)
        facing = float(np.arctan2(cam_xy[1] - xy[1], cam_xy[0] - xy[0]))
        pole = xy
    else:
        facing, offset, _ = geometry
        # the head faces the approaching traffic, whose right is the facing direction's left
        pole = xy + offset * np.array([-np.sin(facing), np.cos(facing)])
    z0, z1 = SIGNAL_HEAD_Z
    top = SIGNAL_ARM_Z[1] if geometry is not None else z0
    parts.add(obj, pole[0], pole[1], facing, 0.09, 0.09, 0.0, top, POLE_GREY)
    span = pole - xy
    dist = float(np.hypot(*span))
    if dist > 0.3:
        mid = 0.5 * (pole + xy)
        heading = float(np.arctan2(span[1], span[0]))
        parts.add(obj, mid[0], mid[1], heading, 0.5 * dist, 0.05, *SIGNAL_ARM_Z, POLE_GREY)
    parts.add(obj, xy[0], xy[1], facing, 0.15, 0.2, z0, z1, SIGNAL_HOUSING)
    front = xy + 0.16 * np.array([np.cos(facing), np.sin(facing)])
    parts.lamps.append((obj, front, facing, state))


# ---- all objects of a frame ------------------------------------------------------------------
def build_parts(
    view: View,
    agent_boxes: np.ndarray,
    agent_types: np.ndarray,
    agent_ids: np.ndarray,
    signals: list,
) -> tuple[Parts, np.ndarray]:
    """Parts of every visible agent and signal, and each object's distance (sorting, haze)."""
    parts = Parts([], [], [], [], [])
    depths: list[float] = []
    cam = view.camera
    boxes = np.asarray(agent_boxes, dtype=np.float64)
    boxes = boxes.reshape(len(boxes), -1)[:, :6] if boxes.size else np.zeros((0, 6))
    if len(boxes):
        centres = view.to_camera(boxes[:, :2], 0.0)
        radius = 0.5 * np.hypot(boxes[:, 3], boxes[:, 4])
        rel = boxes[:, 2] - float(view.ego_pose[2])
        # the camera in each box's frame: a box around the camera (the ego itself) is skipped
        in_x = -(np.cos(rel) * centres[:, 0] + np.sin(rel) * centres[:, 1])
        in_y = np.sin(rel) * centres[:, 0] - np.cos(rel) * centres[:, 1]
        around = (np.abs(in_x) < 0.5 * boxes[:, 3]) & (np.abs(in_y) < 0.5 * boxes[:, 4])
        x, y = centres[:, 0], centres[:, 1]
        left = (cam.fx * y - cam.cx * x) / np.hypot(cam.fx, cam.cx)
        right = (-cam.fx * y - (cam.width - cam.cx) * x) / np.hypot(cam.fx, cam.width - cam.cx)
        seen = (x > NEAR_M - radius) & (x < FAR_M + radius) & (np.maximum(left, right) < radius)
        for i in np.flatnonzero(seen & ~around):
            box = boxes[i]
            obj = len(depths)
            depths.append(float(np.hypot(x[i], y[i])))
            kind, key = int(agent_types[i]), int(agent_ids[i])
            if kind == _VEHICLE:
                _vehicle_parts(parts, obj, box, _pick(CAR_PALETTE, key))
            elif kind in (_PEDESTRIAN, _BICYCLE):
                _person_parts(parts, obj, box, key, kind == _BICYCLE)
            else:
                _static_parts(parts, obj, box, kind)
    if signals:
        sig_cam = view.to_camera(np.array([xy for xy, _, _ in signals]), 0.0)
        for (xy, state, geometry), (x, y, _) in zip(signals, sig_cam, strict=True):
            if x < NEAR_M or x > FAR_M:
                continue  # only signals in front of the camera
            obj = len(depths)
            depths.append(float(np.hypot(x, y)))
            _signal_parts(parts, obj, view, xy, state, geometry)
    return parts, np.array(depths, dtype=np.float64)
