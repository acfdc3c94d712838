"""One NAVSIM scene window (14 frames of a log pickle) → the project's :class:`Scene` record.

Conversions follow navsim.md §1.2–1.6: ego pose = ``ego2global_translation`` (x, y) and the
pyquaternion yaw of ``ego2global_rotation``; ego velocity / acceleration = ``ego_dynamic_state``
in the vehicle frame; annotation boxes rotated by the ego heading and shifted by the rear axle;
velocities of vehicles, pedestrians and bicycles rotated likewise, other classes static; traffic
lights (lane_connector_id, is_red) held for the five 10 Hz states of their 2 Hz frame. The 10 Hz
ego states are interpolated from the 2 Hz frames, as NAVSIM's metric cache interpolates its past
trajectory (navsim.md §3.5, §4.4); nothing downstream of the scorer reads them between frames.
"""

from __future__ import annotations

import numpy as np

from drift.data.geometry import wrap_angle
from drift.data.map import MapLayers
from drift.data.navsim.formats import (
    ANNOTATION_KEYS,
    local_to_global_boxes,
    numeric_order,
    rotate,
    yaw_of_quaternion,
)
from drift.data.scene import (
    AGENT_TYPES,
    CURRENT_FRAME,
    EGO_FRONT_LENGTH,
    EGO_REAR_LENGTH,
    FRAME_INTERVAL_S,
    NUM_FRAMES,
    NUM_HISTORY_FRAMES,
    NUM_STATES,
    STATE_INTERVAL_S,
    TL_GREEN,
    TL_RED,
    Scene,
)
from drift.errors import CacheError

# navsim.md §1.6: nuPlan AGENT_TYPES carry a velocity; the rest become StaticObjects
MOVING_TYPES = ("vehicle", "pedestrian", "bicycle")
STEPS_PER_FRAME = round(FRAME_INTERVAL_S / STATE_INTERVAL_S)  # 5


def ego_pose(frame: dict) -> np.ndarray:
    """(3,) global rear-axle (x, y, heading) of a frame (navsim.md §1.2)."""
    x, y = (float(v) for v in np.asarray(frame["ego2global_translation"], dtype=float)[:2])
    return np.array([x, y, yaw_of_quaternion(frame["ego2global_rotation"])])


def _ego_states(poses: np.ndarray, dynamics: np.ndarray) -> np.ndarray:
    """(66, 7) 10 Hz x, y, heading, vx, vy, ax, ay linearly interpolated from the 14 frames."""
    frame_t = np.arange(NUM_FRAMES) * FRAME_INTERVAL_S
    state_t = np.arange(NUM_STATES) * STATE_INTERVAL_S
    columns = [poses[:, 0], poses[:, 1], np.unwrap(poses[:, 2])] + [
        dynamics[:, k] for k in range(4)
    ]
    states = np.column_stack([np.interp(state_t, frame_t, c) for c in columns])
    states[:, 2] = wrap_angle(states[:, 2])
    states[::STEPS_PER_FRAME, :3] = poses  # the frames themselves, exactly
    return states


def _agents(window: list[dict], poses: np.ndarray, where: str) -> dict[str, object]:
    frame_ix, track_ix, types, boxes, velocities = [], [], [], [], []
    tokens: list[str] = []
    index: dict[str, int] = {}
    for f, frame in enumerate(window):
        anns = frame.get("anns")
        if anns is None:
            raise CacheError(f"{where}: frame {frame['token']} has no annotations (anns)")
        missing = [k for k in ANNOTATION_KEYS if k not in anns]
        if missing:
            raise CacheError(f"{where}: frame {frame['token']} anns lack {', '.join(missing)}")
        gt = np.asarray(anns["gt_boxes"], dtype=np.float64).reshape(-1, 7)
        names = [str(n) for n in anns["gt_names"]]
        vel = np.asarray(anns["gt_velocity_3d"], dtype=np.float64).reshape(-1, 3)
        if not len(gt) == len(names) == len(vel) == len(anns["track_tokens"]):
            raise CacheError(f"{where}: frame {frame['token']} anns arrays differ in length")
        unknown = sorted(set(names) - set(AGENT_TYPES))
        if unknown:
            raise CacheError(f"{where}: frame {frame['token']} unknown class(es) {unknown}")
        # navsim.md §1.2: x, y, z, length, width, height, yaw in the ego frame
        xyh = local_to_global_boxes(gt[:, [0, 1, 6]], poses[f])
        moving = np.array([n in MOVING_TYPES for n in names], dtype=bool)
        v = np.where(moving[:, None], rotate(vel[:, :2], float(poses[f, 2])), 0.0)
        for token in anns["track_tokens"]:
            token = str(token)
            if token not in index:
                index[token] = len(tokens)
                tokens.append(token)
            track_ix.append(index[token])
        frame_ix.append(np.full(len(gt), f, dtype=np.int8))
        types.append(np.array([AGENT_TYPES.index(n) for n in names], dtype=np.int8))
        boxes.append(np.column_stack([xyh, gt[:, 3:6]]))
        velocities.append(v.reshape(-1, 2))
    return {
        "agent_frame": np.concatenate(frame_ix),
        "agent_track": np.asarray(track_ix, dtype=np.int32),
        "agent_type": np.concatenate(types),
        "agent_box": np.concatenate(boxes).reshape(-1, 6),
        "agent_velocity": np.concatenate(velocities).reshape(-1, 2),
        "agent_tokens": tokens,
    }


def _traffic_lights(window: list[dict], patch: MapLayers) -> tuple[list[str], np.ndarray]:
    """Connectors with a light in any frame that lie in the map patch, and their (66, C) states."""
    per_frame = [
        {
            str(int(cid)) if not isinstance(cid, str) else cid: bool(red)
            for cid, red in f["traffic_lights"]
        }
        for f in window
    ]
    seen = {cid for lights in per_frame for cid in lights}
    ids = numeric_order([cid for cid in seen if cid in patch.lanes])
    states = np.full((NUM_STATES, len(ids)), TL_GREEN, dtype=np.uint8)
    for f, lights in enumerate(per_frame):
        row = np.array([TL_RED if lights.get(c, False) else TL_GREEN for c in ids], dtype=np.uint8)
        states[f * STEPS_PER_FRAME : (f + 1) * STEPS_PER_FRAME] = row
    return ids, states


def _start_lane(layers: MapLayers, pose: np.ndarray, route_lanes: list[str]) -> str:
    """The route lane under the rear axle with the smallest heading error, else the nearest
    route lane (navsim.md §3.14 step 3, for the scene's drawn route centerline only; the scorer
    computes PDM-Closed's own)."""
    import shapely

    from drift.data.geometry import polyline_headings

    point = shapely.Point(pose[:2])
    best, best_key = route_lanes[0], (1, np.inf)
    for lane_id in route_lanes:
        lane = layers.lanes[lane_id]
        polygon = shapely.Polygon(lane.polygon)
        if polygon.contains(point):
            k = int(np.argmin(np.linalg.norm(lane.centerline - pose[:2], axis=1)))
            error = polyline_headings(lane.centerline)[k] - pose[2]
            key = (0, abs(float(wrap_angle(error))))
        else:
            key = (1, float(polygon.distance(point)))
        if key < best_key:
            best, best_key = lane_id, key
    return best


def scene_from_window(
    window: list[dict], split: str, layers: MapLayers, predecessor: str, where: str
) -> Scene:
    """The Scene of 14 frames (navsim.md §1.3; frame 3 is the current one). ``layers`` is the
    scene's whole map; ``where`` names the log in error messages."""
    from drift.data.route import route_centerline

    if len(window) != NUM_FRAMES:
        raise CacheError(f"{where}: a scene needs {NUM_FRAMES} frames, got {len(window)}")
    current = window[CURRENT_FRAME]
    poses = np.stack([ego_pose(f) for f in window])
    dynamics = np.array([np.asarray(f["ego_dynamic_state"], dtype=float)[:4] for f in window])
    commands = np.array(
        [np.asarray(f["driving_command"], dtype=np.int8)[:4] for f in window[:NUM_HISTORY_FRAMES]]
    )
    pose = poses[CURRENT_FRAME]
    centre = pose[:2] + (EGO_FRONT_LENGTH - EGO_REAR_LENGTH) / 2 * np.array(
        [np.cos(pose[2]), np.sin(pose[2])]
    )
    patch = layers.patch(centre)
    tl_ids, tl_state = _traffic_lights(window, patch)
    blocks = [str(r) for r in current["roadblock_ids"]]
    lanes = [
        lane for rb in blocks if rb in layers.roadblocks for lane in layers.roadblocks[rb].lane_ids
    ]
    centerline = np.zeros((0, 3))
    if lanes:
        centerline = route_centerline(layers, _start_lane(layers, pose, lanes), blocks, lanes)
    return Scene(
        token=str(current["token"]),
        source="navsim",
        split=split,
        log_name=str(current["log_name"]),
        map_name=layers.name,  # the location after NAVSIM's alias (navsim.md §1.6)
        timestamp_us=int(current["timestamp"]),
        predecessor_token=predecessor,
        ego_poses=poses,
        ego_velocity=dynamics[:, :2].astype(np.float32),
        ego_acceleration=dynamics[:, 2:4].astype(np.float32),
        driving_command=commands,
        ego_states=_ego_states(poses, dynamics),
        **_agents(window, poses, where),
        tl_connector_ids=tl_ids,
        tl_state=tl_state,
        route_roadblock_ids=blocks,
        route_lane_ids=lanes,
        route_centerline=centerline,
    )
