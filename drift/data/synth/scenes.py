"""Cut scenes out of one recorded SUMO simulation (the `synth` source's core).

A scene is an ego vehicle of the Pacifica type at a current step on the 0.5 s grid, with its
window (−1.5 … 5.0 s) fully recorded and fully inside the split's region (see regions.py).
Scenes come in runs of consecutive 0.5 s steps of one ego, so that each but the first has its
predecessor in the cache (two-frame extended comfort, navsim.md §4.5).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np

from drift.data.geometry import wrap_angle
from drift.data.map import MapLayers
from drift.data.route import driving_command, route_centerline, starting_lane
from drift.data.scene import (
    CURRENT_FRAME,
    EGO_FRONT_LENGTH,
    EGO_REAR_LENGTH,
    NUM_FRAMES,
    NUM_HISTORY_FRAMES,
    NUM_PAST_STATES,
    NUM_STATES,
    TL_GREEN,
    TL_RED,
    TL_YELLOW,
    Scene,
)
from drift.data.synth.demand import EGO_TYPE
from drift.data.synth.simulate import FRAME_STEPS, KIND_PEDESTRIAN, STEP_LENGTH, SimLog
from drift.data.synth.sumo_map import NetworkIndex

FUTURE_STEPS = NUM_STATES - NUM_PAST_STATES - 1  # 50
ROUTE_AHEAD_M = 400.0  # route roadblocks kept ahead of the ego
# SUMO signal characters → TL_* (sumo.md: a red link is NAVSIM's red lane connector;
# navsim.md §1.2: yellow counts as not red). 'u' (red-yellow) still forbids driving.
TL_CODE = {"r": TL_RED, "u": TL_RED, "y": TL_YELLOW, "Y": TL_YELLOW}
TIMESTAMP_BASE_US = 1_700_000_000_000_000


def stable_hex(*parts: object) -> str:
    return hashlib.sha256("|".join(str(p) for p in parts).encode()).hexdigest()[:16]


@dataclass
class Candidate:
    agent: int
    step: int  # current step of the run's first scene
    rows: np.ndarray  # row indices of the ego from step − 15 to the run's last step + 50


class SceneCutter:
    """Turns (ego, step) candidates of one SimLog into Scene records."""

    def __init__(
        self,
        log: SimLog,
        index: NetworkIndex,
        regions: dict[str, str],
        split: str,
        warmup_s: float,
        allow_turnarounds: bool = False,
    ):
        self.log = log
        self.index = index
        self.layers: MapLayers = index.layers
        self.split = split
        self.warmup_steps = int(round(warmup_s / STEP_LENGTH))
        # SUMO lane name → map lane id and its region
        self.lane_map = np.array(
            [index.lane_of_sumo.get(n, "") for n in log.lane_names] + [""], dtype=object
        )
        # a window is usable if every ego lane is in the split's region (and, unless allowed, no
        # U-turn: random trips on dead-end streets make SUMO turn around far more than people do)
        in_split = [
            bool(m)
            and regions.get(m) == split
            and (allow_turnarounds or m not in index.turnarounds)
            for m in self.lane_map[:-1]
        ]
        self.lane_in_split = np.array(in_split + [False], dtype=bool)  # index −1 → off-map
        order = np.lexsort((log.row_step, log.row_agent))
        self.agent_rows: dict[int, np.ndarray] = {}
        bounds = np.flatnonzero(np.diff(log.row_agent[order])) + 1
        for chunk in np.split(order, bounds):
            if len(chunk):
                self.agent_rows[int(log.row_agent[chunk[0]])] = chunk
        self._rear_tracks: dict[int, np.ndarray] = {}
        self.tl_of_connector: dict[str, tuple[int, int]] = {}
        for t, tls in enumerate(log.tl_ids):
            for link, connectors in enumerate(index.tl_links.get(tls, [])):
                for cid in connectors:
                    self.tl_of_connector.setdefault(cid, (t, link))

    # ---- candidates ----------------------------------------------------------------------
    def candidates(self, run_length: int) -> list[Candidate]:
        log = self.log
        out = []
        span = NUM_PAST_STATES + FUTURE_STEPS + FRAME_STEPS * (run_length - 1)
        for agent, rows in self.agent_rows.items():
            if log.agent_kind[agent] == KIND_PEDESTRIAN or log.agent_vtype[agent] != EGO_TYPE:
                continue
            if log.agent_names[agent] in log.teleported or len(rows) <= span:
                continue
            steps = log.row_step[rows]
            if steps[-1] - steps[0] != len(steps) - 1:  # a gap in the record: skip this vehicle
                continue
            bad = np.concatenate([[0], np.cumsum(~self.lane_in_split[log.row_lane[rows]])])
            for k in range(NUM_PAST_STATES, len(rows) - span + NUM_PAST_STATES):
                step = int(steps[k])
                if step % FRAME_STEPS or step < self.warmup_steps:
                    continue
                lo, hi = k - NUM_PAST_STATES, k - NUM_PAST_STATES + span + 1
                if bad[hi] - bad[lo] == 0:
                    out.append(Candidate(agent, step, rows[lo:hi]))
        return out

    # ---- ego ------------------------------------------------------------------------------
    def rear_axle_track(self, agent: int) -> np.ndarray:
        """(n, 3) rear-axle x, y, heading over all rows of a vehicle, as a tractrix of its front.

        SUMO moves the front bumper along lane shapes and its angle can jump at lane joints;
        the rear axle, pulled along at the fixed front-to-rear-axle distance, gives a path and
        heading a kinematic bicycle can follow (the heading is always the direction of travel).
        """
        if agent not in self._rear_tracks:
            state = self.log.row_state[self.agent_rows[agent]]
            front = state[:, :2]
            rear = np.empty_like(front)
            rear[0] = front[0] - EGO_FRONT_LENGTH * np.array(
                [np.cos(state[0, 2]), np.sin(state[0, 2])]
            )
            # the recurrence in Python floats: the same IEEE operations in the same order as
            # front[i] − L·pull / max(‖pull‖, 1e-9) on arrays (‖·‖ = √(x² + y²)), 10× faster
            xs, ys = front[:, 0].tolist(), front[:, 1].tolist()
            rx, ry = float(rear[0, 0]), float(rear[0, 1])
            out_x, out_y = [rx], [ry]
            length = float(EGO_FRONT_LENGTH)
            for fx, fy in zip(xs[1:], ys[1:], strict=True):
                px, py = fx - rx, fy - ry
                norm = max(math.sqrt(px * px + py * py), 1e-9)
                rx, ry = fx - length * px / norm, fy - length * py / norm
                out_x.append(rx)
                out_y.append(ry)
            rear[:, 0], rear[:, 1] = out_x, out_y
            pull = front - rear
            self._rear_tracks[agent] = np.column_stack([rear, np.arctan2(pull[:, 1], pull[:, 0])])
        return self._rear_tracks[agent]

    def ego_states(self, agent: int, rows: np.ndarray, context: bool = False) -> np.ndarray:
        """(n, 7) rear-axle x, y, heading, vx, vy, ax, ay for consecutive rows of a vehicle.

        ``context``: the yaw rate behind ay takes central differences with the rows just outside
        ``rows`` too, so that an instant has one ay whichever window it is cut in (a log has
        one value per frame, navsim.md §1.2); without it the window's end rows use one-sided
        differences (the candidate filters, kept as they selected the benchmark's scenes)."""
        offset = self._row_offset(agent, rows[0])
        full = self.rear_axle_track(agent)
        track = full[offset : offset + len(rows)]
        state = self.log.row_state[rows]
        lo, hi = offset, offset + len(rows)
        if context:
            lo, hi = max(lo - 1, 0), min(hi + 1, len(full))
        yaw_rate = (
            np.gradient(np.unwrap(full[lo:hi, 2]), STEP_LENGTH)[
                offset - lo : offset - lo + len(rows)
            ]
            if hi - lo > 1
            else np.zeros(len(rows))
        )
        # vx: SUMO's speed; vy: sublane lateral speed; ax: SUMO's acceleration; ay = v · yaw rate
        return np.column_stack(
            [
                track[:, :2],
                wrap_angle(track[:, 2]),
                state[:, 3],
                state[:, 4],
                state[:, 5],
                state[:, 3] * yaw_rate,
            ]
        )

    def _row_offset(self, agent: int, row: int) -> int:
        rows = self.agent_rows[agent]
        return int(np.flatnonzero(rows == row)[0])

    def start_lane(self, row: int) -> str:
        return str(self.lane_map[self.log.row_lane[row]])

    def route(self, agent: int, rows: np.ndarray) -> tuple[list[str], list[str]]:
        """Route roadblocks (from two edges back, about 400 m ahead) and their lane ids, from the
        edge of the first non-internal lane at or after the current row (a junction's internal
        lane belongs to no edge: the edge it leads to counts)."""
        current = None
        for row in rows[NUM_PAST_STATES:]:
            name = self.log.lane_names[self.log.row_lane[row]]
            if not name.startswith(":"):
                current = name.rsplit("_", 1)[0]
                break
        return route_from_edges(self.index, self.log.agent_route[agent], current)

    def command_at(
        self, row: int, ego_pose: np.ndarray, blocks: list[str], lanes: list[str]
    ) -> tuple[int, np.ndarray]:
        return command_from_lane(self.layers, self.start_lane(row), ego_pose, blocks, lanes)

    # ---- agents and lights ----------------------------------------------------------------
    def agents_at(self, step: int, ego_agent: int, ego_xy: np.ndarray, radius: float):
        log = self.log
        lo, hi = log.step_start[step], log.step_start[step + 1]
        agents = log.row_agent[lo:hi]
        state = log.row_state[lo:hi]
        keep = (agents != ego_agent) & (
            np.hypot(state[:, 0] - ego_xy[0], state[:, 1] - ego_xy[1]) < radius
        )
        agents, state = agents[keep], state[keep]
        boxes, velocity, types = boxes_from_states(
            state, log.agent_dims[agents], log.agent_kind[agents]
        )
        return agents, boxes, velocity, types

    def light_states(self, connector_ids: list[str], steps: np.ndarray) -> np.ndarray:
        """(len(steps), C) uint8 TL_* of each controlled connector."""
        return light_codes(
            self.tl_of_connector, connector_ids, [self.log.tl_states[step] for step in steps]
        )

    def signal_heads(self, connector_ids: list[str], states: np.ndarray) -> np.ndarray:
        """(L, 3) x, y, state of one signal head per controlled incoming lane, at its stop line."""
        per_lane: dict[str, int] = {}
        for cid, state in zip(connector_ids, states, strict=True):
            incoming = self.layers.lanes[cid].incoming[0]
            per_lane[incoming] = min(per_lane.get(incoming, TL_RED), int(state))  # most permissive
        heads = []
        for lane_id, state in per_lane.items():
            lane = self.layers.lanes[lane_id]
            end, before = lane.centerline[-1], lane.centerline[-2]
            d = (end - before) / max(np.linalg.norm(end - before), 1e-9)
            right = np.array([d[1], -d[0]])
            xy = end + right * (lane.width / 2 + 0.8)  # roadside pole at the stop line
            heads.append((xy[0], xy[1], state))
        return np.asarray(heads, dtype=np.float64).reshape(-1, 3)

    # ---- the scene ------------------------------------------------------------------------
    def cut(
        self,
        cand: Candidate,
        offset: int,
        token: str,
        predecessor: str,
        log_name: str,
        agent_radius: float,
    ) -> tuple[Scene, dict]:
        """Scene ``offset`` (0, 1, …) of a run; also returns what the camera needs per frame."""
        log = self.log
        rows = cand.rows[offset * FRAME_STEPS : offset * FRAME_STEPS + NUM_STATES]
        step = cand.step + offset * FRAME_STEPS
        states = self.ego_states(cand.agent, rows, context=True)
        frame_idx = np.arange(NUM_FRAMES) * FRAME_STEPS
        ego_poses = states[frame_idx, :3]
        blocks, lanes = self.route(cand.agent, rows)
        commands = np.zeros((NUM_HISTORY_FRAMES, 4), dtype=np.int8)
        centerline = None
        for f in range(NUM_HISTORY_FRAMES):
            command, line = self.command_at(rows[frame_idx[f]], ego_poses[f], blocks, lanes)
            commands[f, command] = 1
            if f == CURRENT_FRAME:
                centerline = line

        agent_frame, agent_track, agent_type, agent_box, agent_velocity = [], [], [], [], []
        track_of: dict[int, int] = {}
        tokens: list[str] = []
        for f in range(NUM_FRAMES):
            ids, boxes, velocity, types = self.agents_at(
                step + (f - CURRENT_FRAME) * FRAME_STEPS, cand.agent, ego_poses[f, :2], agent_radius
            )
            for a in ids:
                if int(a) not in track_of:
                    track_of[int(a)] = len(tokens)
                    tokens.append(stable_hex("track", log_name, log.agent_names[a]))
            agent_frame.append(np.full(len(ids), f, dtype=np.int8))
            agent_track.append(np.array([track_of[int(a)] for a in ids], dtype=np.int32))
            agent_type.append(types)
            agent_box.append(boxes)
            agent_velocity.append(velocity)

        pose = ego_poses[CURRENT_FRAME]
        centre = pose[:2] + (EGO_FRONT_LENGTH - EGO_REAR_LENGTH) / 2 * np.array(
            [np.cos(pose[2]), np.sin(pose[2])]
        )
        patch = self.layers.patch(centre)
        tl_ids = sorted((c for c in patch.lanes if c in self.tl_of_connector), key=int)
        state_steps = step - NUM_PAST_STATES + np.arange(NUM_STATES)
        tl_state = self.light_states(tl_ids, state_steps)

        scene = Scene(
            token=token,
            source="synth",
            split=self.split,
            log_name=log_name,
            map_name=self.layers.name,
            timestamp_us=TIMESTAMP_BASE_US + int(step) * 100_000,
            predecessor_token=predecessor,
            ego_poses=ego_poses,
            ego_velocity=states[frame_idx, 3:5].astype(np.float32),
            ego_acceleration=states[frame_idx, 5:7].astype(np.float32),
            driving_command=commands,
            ego_states=states,
            agent_frame=np.concatenate(agent_frame),
            agent_track=np.concatenate(agent_track),
            agent_type=np.concatenate(agent_type),
            agent_box=np.concatenate(agent_box).reshape(-1, 6),
            agent_velocity=np.concatenate(agent_velocity).reshape(-1, 2),
            agent_tokens=tokens,
            tl_connector_ids=tl_ids,
            tl_state=tl_state,
            route_roadblock_ids=blocks,
            route_lane_ids=lanes,
            route_centerline=centerline,
        )
        return scene, {"patch": patch}


def boxes_from_states(
    state: np.ndarray, dims: np.ndarray, kind: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scene boxes of agents from their SUMO states: (boxes (n, 6) global centre x, y, heading,
    length, width, height; velocity (n, 2) global; types (n,) int8 AGENT_TYPES index).

    ``state`` (n, 6) is the SimLog row (front-bumper x, y, yaw, speed, lateral speed, accel),
    ``dims`` (n, 3) and ``kind`` (n,) KIND_*. SUMO places a vehicle at its front bumper, so the
    box centre is half a length behind it; a person's position is its centre. Pure, so that
    the cut scenes and the closed loop's live scenes (drift/closed_loop/observe.py) make the
    same boxes from the same states."""
    yaw = state[:, 2]
    direction = np.column_stack([np.cos(yaw), np.sin(yaw)])
    vehicle = kind != KIND_PEDESTRIAN
    centre = state[:, :2] - np.where(vehicle, dims[:, 0] / 2, 0.0)[:, None] * direction
    normal = np.column_stack([-direction[:, 1], direction[:, 0]])
    velocity = state[:, 3:4] * direction + state[:, 4:5] * normal
    boxes = np.column_stack([centre, wrap_angle(yaw), dims])
    types = np.where(vehicle, 0, 1).astype(np.int8)  # AGENT_TYPES: vehicle, pedestrian
    return boxes, velocity, types


def route_from_edges(
    index: NetworkIndex, edges: list[str], current: str | None
) -> tuple[list[str], list[str]]:
    """Route roadblocks and their lane ids along the SUMO route ``edges``: from two edges before
    ``current`` (the ego's edge; its first occurrence, the route's start when absent) to about
    ``ROUTE_AHEAD_M`` ahead, stopping where the map has no roadblock or connector for an edge.
    Shared by the cutter and the closed loop, which knows the edge only from the live lane."""
    ri = edges.index(current) if current in edges else 0
    blocks: list[str] = []
    ahead = 0.0
    for i in range(max(0, ri - 2), len(edges)):
        if edges[i] not in index.roadblock_of_edge:
            break
        if blocks and i > 0:
            rbc = index.roadblock_connector_of.get((edges[i - 1], edges[i]))
            if rbc is None:
                break
            blocks.append(rbc)
        blocks.append(index.roadblock_of_edge[edges[i]])
        if i >= ri:
            ahead += index.edge_length.get(edges[i], 0.0)
            if ahead > ROUTE_AHEAD_M:
                break
    lanes = [lane for rb in blocks for lane in index.layers.roadblocks[rb].lane_ids]
    return blocks, lanes


def command_from_lane(
    layers: MapLayers, hint: str, ego_pose: np.ndarray, blocks: list[str], lanes: list[str]
) -> tuple[int, np.ndarray]:
    """(driving command index, route centerline) at ``ego_pose``; ``hint`` is the map lane of
    the ego's SUMO lane (``starting_lane`` searches around it)."""
    start = starting_lane(layers, ego_pose, hint, lanes)
    centerline = route_centerline(layers, start, blocks, lanes)
    return driving_command(centerline, ego_pose), centerline


def light_codes(
    tl_of_connector: dict[str, tuple[int, int]],
    connector_ids: list[str],
    tl_states: list[list[str]],
) -> np.ndarray:
    """(len(tl_states), C) uint8 TL_* of each connector, from per-step lists of SUMO state
    strings (one per traffic light, SimLog.tl_ids order); a link the string lacks is green."""
    out = np.full((len(tl_states), len(connector_ids)), TL_GREEN, dtype=np.uint8)
    for j, cid in enumerate(connector_ids):
        t, link = tl_of_connector[cid]
        for i, states in enumerate(tl_states):
            state = states[t]
            out[i, j] = TL_CODE.get(state[link], TL_GREEN) if link < len(state) else TL_GREEN
    return out
