"""The scene record (ARCHITECTURE.md "Data flow" step 1), shared by every source.

Global quantities are float64 in the map's frame (metres, x east, y north, heading CCW from +x);
everything a planner sees is derived in the local rear-axle frame of the current ego pose.
Frame layout follows NAVSIM's standard scene (navsim.md §1.3): 4 history frames at 2 Hz
(t = −1.5, −1.0, −0.5, 0 s; index 3 is the current frame) and 10 future frames (0.5 … 5.0 s).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from drift.data.geometry import global_to_local

NUM_HISTORY_FRAMES = 4  # navsim.md §1.3: including the current frame
NUM_FUTURE_FRAMES = 10  # navsim.md §1.3
NUM_FRAMES = NUM_HISTORY_FRAMES + NUM_FUTURE_FRAMES
CURRENT_FRAME = NUM_HISTORY_FRAMES - 1  # index 3
FRAME_INTERVAL_S = 0.5  # 2 Hz frames
STATE_INTERVAL_S = 0.1  # 10 Hz states for scoring
# 10 Hz states cover −1.5 … 5.0 s: 15 past + current + 50 future (navsim.md §3.5: 5 s future)
NUM_PAST_STATES = 15
NUM_STATES = NUM_PAST_STATES + 1 + 50
CURRENT_STATE = NUM_PAST_STATES
NUM_TRAJECTORY_POSES = 8  # navsim.md §1.4: 8 poses at 0.5 … 4.0 s, t = 0 excluded

# navsim.md §1.2: driving_command one-hot order
COMMANDS = ("left", "straight", "right", "unknown")
# navsim.md §1.2: annotation class names
AGENT_TYPES = (
    "vehicle",
    "pedestrian",
    "bicycle",
    "traffic_cone",
    "barrier",
    "czone_sign",
    "generic_object",
)
# traffic-light state codes of ``tl_state``; NAVSIM's is_red is true only for RED (navsim.md §1.2)
TL_GREEN, TL_YELLOW, TL_RED = 0, 1, 2

# Pacifica footprint (navsim.md §3.3 vehicle parameters), the ego of every scene
EGO_WIDTH = 2.297
EGO_FRONT_LENGTH = 4.049  # rear axle → front bumper
EGO_REAR_LENGTH = 1.127  # rear axle → rear bumper
EGO_LENGTH = EGO_FRONT_LENGTH + EGO_REAR_LENGTH
EGO_HEIGHT = 1.777
EGO_HALF_LENGTH = EGO_LENGTH / 2  # 2.588
EGO_HALF_WIDTH = EGO_WIDTH / 2  # 1.1485
REAR_AXLE_TO_CENTER = EGO_HALF_LENGTH - EGO_REAR_LENGTH  # 1.461 m, navsim.md §3.4
WHEEL_BASE = 3.089  # navsim.md §3.3: nuPlan get_pacifica_parameters


def scene_token(source: str, split: str, seed: int, index: int) -> str:
    """16 hex characters, stable for a given (source, split, seed, index)."""
    return hashlib.sha256(f"{source}|{split}|{seed}|{index}".encode()).hexdigest()[:16]


@dataclass
class Scene:
    """One scene: planner inputs, scorer targets and metric-cache fields.

    Arrays are NumPy; shapes are given per field. Camera frames live in the cache's
    memory-mapped image file, not here (see ``drift.data.cache``).
    """

    token: str  # 16 hex
    source: str  # "synth" | "navsim"
    split: str
    log_name: str
    map_name: str  # key of the network map in the cache's maps/
    timestamp_us: int  # current frame
    predecessor_token: str  # the same ego 0.5 s earlier, "" when not in the cache
    # --- ego -------------------------------------------------------------------------------
    ego_poses: np.ndarray  # (14, 3) float64 global rear-axle (x, y, heading) at the 2 Hz frames
    ego_velocity: np.ndarray  # (14, 2) float32 (vx, vy) in the vehicle frame
    ego_acceleration: np.ndarray  # (14, 2) float32 (ax, ay) in the vehicle frame
    driving_command: (
        np.ndarray
    )  # (4, 4) int8 one-hot per history frame (left, straight, right, unknown)
    ego_states: np.ndarray  # (66, 7) float64 10 Hz, t = −1.5 … 5.0: x, y, heading, vx, vy, ax, ay
    # --- agents at the 2 Hz frames (flat, like NAVSIM's per-frame annotations) --------------
    agent_frame: np.ndarray  # (M,) int8 frame index 0 … 13
    agent_track: np.ndarray  # (M,) int32 index into agent_tokens
    agent_type: np.ndarray  # (M,) int8 index into AGENT_TYPES
    agent_box: np.ndarray  # (M, 6) float64 global x, y, heading, length, width, height (box centre)
    agent_velocity: np.ndarray  # (M, 2) float64 global (vx, vy); 0 for static objects
    agent_tokens: list[str]  # (T,) track tokens, 16 hex
    # --- traffic lights ------------------------------------------------------------------------
    tl_connector_ids: list[str]  # (C,) lane-connector ids controlled by a signal, near the ego
    tl_state: np.ndarray  # (66, C) uint8 TL_* at the 10 Hz states, t = −1.5 … 5.0
    # --- route -------------------------------------------------------------------------------
    route_roadblock_ids: list[str]  # the ego route's roadblocks and roadblock connectors, in order
    route_lane_ids: list[str]  # lanes and lane connectors of the route
    route_centerline: np.ndarray  # (P, 3) float64 global (x, y, heading), passes the ego
    # --- metric-cache fields added by later stages (PDM-Closed: the scorer issue) -------------
    # arrays keyed by name ("pdm_states_v2"), lists of ids and dicts of scores: plain data the
    # cache stores without pickle (drift.data.records), tuples coming back as lists
    extras: dict[str, Any] = field(default_factory=dict)

    # ---- derived views ---------------------------------------------------------------------
    @property
    def ego_pose(self) -> np.ndarray:
        """(3,) global rear-axle pose at the current frame."""
        return self.ego_poses[CURRENT_FRAME]

    @property
    def command(self) -> str:
        return COMMANDS[int(np.argmax(self.driving_command[CURRENT_FRAME]))]

    @property
    def ego_speed(self) -> float:
        return float(np.hypot(*self.ego_velocity[CURRENT_FRAME]))

    def history_poses(self) -> np.ndarray:
        """(4, 3) float32 history ego poses relative to the current frame (NAVSIM AgentInput)."""
        local = global_to_local(self.ego_poses[:NUM_HISTORY_FRAMES], self.ego_pose)
        return local.astype(np.float32)

    def human_trajectory(self) -> np.ndarray:
        """(8, 3) float32 logged future at 0.5 … 4.0 s, local frame (navsim.md §1.3)."""
        future = self.ego_poses[CURRENT_FRAME + 1 : CURRENT_FRAME + 1 + NUM_TRAJECTORY_POSES]
        return global_to_local(future, self.ego_pose).astype(np.float32)

    def past_trajectory(self) -> np.ndarray:
        """(16, 3) local ego poses at 10 Hz from −1.5 s to 0 s."""
        return global_to_local(self.ego_states[: CURRENT_STATE + 1, :3], self.ego_pose)

    def ego_status(self) -> np.ndarray:
        """(4,) float32 (vx, vy, ax, ay) at the current frame: the paper's s_ego (§III-A)."""
        return np.concatenate(
            [self.ego_velocity[CURRENT_FRAME], self.ego_acceleration[CURRENT_FRAME]]
        ).astype(np.float32)

    def agents_at(self, frame: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(boxes (n, 6), velocities (n, 2), types (n,), track indices (n,)) at a 2 Hz frame."""
        m = self.agent_frame == frame
        return self.agent_box[m], self.agent_velocity[m], self.agent_type[m], self.agent_track[m]

    def red_connectors(self, state_index: int) -> list[str]:
        """Lane-connector ids whose light is RED at a 10 Hz state index (0 = −1.5 s)."""
        reds = np.flatnonzero(self.tl_state[state_index] == TL_RED)
        return [self.tl_connector_ids[i] for i in reds]

    # ---- (de)serialization -----------------------------------------------------------------
    def to_record(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_record(cls, record: dict) -> Scene:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in record.items() if k in names})


# the Python type of each record field, from its annotation: a reader of a file someone else
# wrote checks a record against it (record_problem) before building a Scene of it
_KINDS = {"np.ndarray": np.ndarray, "str": str, "int": int, "list[str]": list}
_KINDS["dict[str, Any]"] = dict
RECORD_TYPES: dict[str, type] = {f.name: _KINDS[f.type] for f in fields(Scene)}


def record_problem(record: object) -> str | None:
    """Why ``record`` is not a scene record (not a dict, a field missing or of another type);
    None when it is one."""
    if not isinstance(record, dict):
        return f"a scene record is a dict, not a {type(record).__name__}"
    for name, kind in RECORD_TYPES.items():
        if name not in record:
            return f"scene record without field {name}"
        value = record[name]
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            return f"scene field {name} is a {type(value).__name__}, not a {kind.__name__}"
        if kind is list and not all(isinstance(v, str) for v in value):
            return f"scene field {name} holds something other than strings"
    return None
