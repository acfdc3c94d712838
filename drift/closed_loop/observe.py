"""What a planner sees at one closed-loop decision: a Scene and its camera frames, built from the
live simulation as the scene builder builds them from a recorded one (issue 18).

``LiveObserver(scene, cutter, layers, camera).observe(driven, frames, ego_id)`` takes the ego's
driven states of the last 1.5 s and the live ``AgentFrame``s of the 4 history frames (−1.5,
−1.0, −0.5, 0 s) and returns the Scene the cutter (drift/data/synth/scenes.py ``SceneCutter.cut``)
would cut there, with the same arithmetic (the shared pure functions ``boxes_from_states``,
``route_from_edges``, ``command_from_lane``, ``light_codes``), and the frames rendered as the
builder renders them (source.py ``render_frames``). At the scene's own step, with the logged ego
states and the logged frames, the result equals the cached scene's history and its images bit
for bit (tests/test_closed_loop_observe.py); the one exception is the edge the route counts
from when the ego is inside a junction (``LiveObserver._current_edge``).

A live scene has no future: the future frames and 10 Hz states (ego poses, velocities,
accelerations, light states) repeat the current ones, no agent is listed at a future frame, and
``extras`` is empty (no cached PDM-Closed plan). ``human_trajectory()`` of a live scene is the
current pose repeated: nothing in the closed loop may read it (the closed loop's human reads the
re-simulated track, planners.py ``LoggedHuman``).
"""

from __future__ import annotations

from itertools import pairwise

import numpy as np
from shapely.geometry import LineString, Point, Polygon

from drift.closed_loop.frames import AgentFrame
from drift.data.config import SynthConfig
from drift.data.geometry import polyline_headings, wrap_angle
from drift.data.map import MapLayers
from drift.data.scene import (
    CURRENT_FRAME,
    CURRENT_STATE,
    EGO_FRONT_LENGTH,
    EGO_REAR_LENGTH,
    NUM_FRAMES,
    NUM_HISTORY_FRAMES,
    NUM_STATES,
    Scene,
)
from drift.data.synth.camera import CameraModel
from drift.data.synth.scene_frames import render_frames
from drift.data.synth.scenes import (
    TIMESTAMP_BASE_US,
    SceneCutter,
    boxes_from_states,
    command_from_lane,
    light_codes,
    route_from_edges,
    stable_hex,
)
from drift.data.synth.simulate import FRAME_STEPS
from drift.data.synth.sumo_map import NetworkIndex
from drift.errors import DriftError
from drift.scoring.constants import AX, AY, STATE_SIZE, VX, VY, X

HISTORY_STATES = CURRENT_STATE + 1  # 16 driven states at 10 Hz, −1.5 … 0 s
# the annotation radius of the builder's default config (build.json's source_config has the
# one a cache was built with: pass that)
DEFAULT_AGENT_RADIUS_M = SynthConfig.__dataclass_fields__["agent_radius_m"].default
MATCH_RADIUS_M = 10.0  # ghost ego off every lane: the nearest lane within this is its lane


def frame_box_dicts(frame: AgentFrame, log_name: str, ego_id: str | None) -> list[dict]:
    """Every agent of ``frame`` but ``ego_id`` as the scorer's box dicts (metric_cache.py
    ``frame_boxes`` / ``observation_from_tracks``: token, type, is_agent, x, y, heading, length,
    width, vx, vy), with the boxes and track tokens the live scenes give them."""
    from drift.scoring.metric_cache import box_dict

    keep = np.array([name != ego_id for name in frame.names], dtype=bool)
    boxes, velocity, types = boxes_from_states(
        frame.state[keep], frame.dims[keep], frame.kind[keep]
    )
    names = [n for n, k in zip(frame.names, keep, strict=True) if k]
    return [
        box_dict(stable_hex("track", log_name, name), kind, box, v)
        for name, box, v, kind in zip(names, boxes, velocity, types, strict=True)
    ]


class LiveObserver:
    """Builds the live Scene and camera frames of one episode's decisions.

    ``scene`` is the episode's cached scene (token, log name, split, map name come from it),
    ``cutter`` the SceneCutter of its re-simulated log (drift/closed_loop/provenance.py
    ``resolve``), ``layers`` the network's map, ``camera`` the cache's camera
    (``CameraModel.cam_f0(build.json's image_width)``). ``ghost``: the planner's ego is not in
    SUMO (log-replay mode), so its lane comes from the map, not from SUMO. ``agent_radius``:
    build.json's ``source_config["agent_radius_m"]``.

    Keeps the frames rendered at earlier decisions of the episode and reuses one when its instant
    and map patch are the same (source.py ``render_frames``'s rule): one new frame per decision
    instead of four while the patch holds.
    """

    def __init__(
        self,
        scene: Scene,
        cutter: SceneCutter,
        layers: MapLayers,
        camera: CameraModel,
        *,
        ghost: bool = False,
        agent_radius: float = DEFAULT_AGENT_RADIUS_M,
    ) -> None:
        if scene.source != "synth":
            raise DriftError(
                f"scene {scene.token} is from source {scene.source!r}: only synth scenes have a "
                "simulation to drive in closed loop"
            )
        self.scene = scene
        self.cutter = cutter
        self.layers = layers
        self.camera = camera
        self.ghost = ghost
        self.agent_radius = float(agent_radius)
        self._agent_of = {name: a for a, name in enumerate(cutter.log.agent_names)}
        self._route_edges: list[str] | None = None
        self._route_lanes: set[str] = set()  # every lane and connector of the whole route
        self._edge_of_roadblock = {rb: e for e, rb in cutter.index.roadblock_of_edge.items()}
        self._rendered: dict = {}  # (step, patch key) → frame, source.py render_frames's ``frames``

    # ---- the public call ------------------------------------------------------------------
    def observe(
        self,
        driven: np.ndarray,
        frames: list[AgentFrame],
        ego_id: str | None,
        lights: list[list[str]] | None = None,
    ) -> tuple[Scene, np.ndarray]:
        """(live Scene, (4, H, W, 3) uint8 camera frames) now.

        ``driven``: (16, 11) the planner's ego at 10 Hz over the last 1.5 s, the scorer's state
        vector (drift/scoring/constants.py X … ANGULAR_ACCELERATION) at the rear axle, the last
        row now; columns X … AY are read, AY as the scenes define it (speed · yaw rate).
        ``frames``: the 4 AgentFrames at the history frame steps, oldest first.
        ``ego_id``: the SUMO vehicle left out of the other agents (the live ego in reactive mode,
        the logged ego in log-replay mode); its route is the ego route; None once it has left
        the simulation (the route seen last is kept).
        ``lights``: optional, the 16 per-step SUMO state lists (SimLog.tl_states rows) of the
        last 1.5 s, for exact 10 Hz light states; without them a step holds the state of the
        latest frame at or before it."""
        driven = np.asarray(driven, dtype=np.float64)
        if driven.shape != (HISTORY_STATES, STATE_SIZE):
            raise DriftError(f"driven states of shape {driven.shape}, need (16, 11)")
        self._check_frames(frames)
        step = frames[-1].step
        states = np.empty((NUM_STATES, AY + 1))
        states[:HISTORY_STATES] = driven[:, X : AY + 1]
        states[HISTORY_STATES:] = states[CURRENT_STATE]  # no future: the present held
        frame_idx = np.arange(NUM_FRAMES) * FRAME_STEPS
        ego_poses = states[frame_idx, :3]

        edges = self._route(ego_id)  # first: a ghost's lane matching prefers the route's lanes
        hints = [self._lane_hint(frame, ego_id, ego_poses[f]) for f, frame in enumerate(frames)]
        current = self._current_edge(frames[-1], ego_id, hints)
        blocks, lanes = route_from_edges(self.cutter.index, edges, current)
        commands = np.zeros((NUM_HISTORY_FRAMES, 4), dtype=np.int8)
        centerline = ego_poses[CURRENT_FRAME][None].copy()
        for f in range(NUM_HISTORY_FRAMES):
            if hints[f] in self.layers.lanes:
                command, line = command_from_lane(
                    self.layers, hints[f], ego_poses[f], blocks, lanes
                )
            else:  # far off every lane: no route to follow
                command, line = 3, ego_poses[f][None].copy()
            commands[f, command] = 1
            if f == CURRENT_FRAME:
                centerline = line

        agent_frame, agent_track, agent_type, agent_box, agent_velocity = [], [], [], [], []
        track_of: dict[str, int] = {}
        tokens: list[str] = []
        for f, frame in enumerate(frames):
            names, boxes, velocity, types = self._agents(frame, ego_id, ego_poses[f, :2])
            for name in names:
                if name not in track_of:
                    track_of[name] = len(tokens)
                    tokens.append(stable_hex("track", self.scene.log_name, name))
            agent_frame.append(np.full(len(names), f, dtype=np.int8))
            agent_track.append(np.array([track_of[n] for n in names], dtype=np.int32))
            agent_type.append(types)
            agent_box.append(boxes)
            agent_velocity.append(velocity)

        pose = ego_poses[CURRENT_FRAME]
        centre = pose[:2] + (EGO_FRONT_LENGTH - EGO_REAR_LENGTH) / 2 * np.array(
            [np.cos(pose[2]), np.sin(pose[2])]
        )
        patch = self.layers.patch(centre)
        tl_of = self.cutter.tl_of_connector
        tl_ids = sorted((c for c in patch.lanes if c in tl_of), key=int)
        tl_state = np.empty((NUM_STATES, len(tl_ids)), dtype=np.uint8)
        tl_state[:HISTORY_STATES] = light_codes(tl_of, tl_ids, self._light_rows(frames, lights))
        tl_state[HISTORY_STATES:] = tl_state[CURRENT_STATE]

        live = Scene(
            token=self.scene.token,
            source=self.scene.source,
            split=self.scene.split,
            log_name=self.scene.log_name,
            map_name=self.scene.map_name,
            timestamp_us=TIMESTAMP_BASE_US + int(step) * 100_000,
            predecessor_token="",  # a live scene has no cached predecessor
            ego_poses=ego_poses,
            ego_velocity=states[frame_idx, VX : VY + 1].astype(np.float32),
            ego_acceleration=states[frame_idx, AX : AY + 1].astype(np.float32),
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
        self._forget_before(step - CURRENT_STATE)
        return live, render_frames(self.cutter, live, patch, self.camera, self._rendered)

    # ---- pieces ---------------------------------------------------------------------------
    def _check_frames(self, frames: list[AgentFrame]) -> None:
        if len(frames) != NUM_HISTORY_FRAMES:
            raise DriftError(f"{len(frames)} agent frames, need 4 (−1.5, −1.0, −0.5, 0 s)")
        now = frames[-1].step
        steps = [frame.step for frame in frames]
        want = [now - (CURRENT_FRAME - f) * FRAME_STEPS for f in range(NUM_HISTORY_FRAMES)]
        if steps != want:
            raise DriftError(f"agent frames at steps {steps}, need {want} (0.5 s apart)")

    def _route(self, ego_id: str | None) -> list[str]:
        if ego_id is not None:
            agent = self._agent_of.get(ego_id)
            if agent is None:
                raise DriftError(f"ego {ego_id!r} is not a vehicle of log {self.scene.log_name}")
            edges = self.cutter.log.agent_route[agent]
            if edges is not self._route_edges:
                self._route_edges = edges
                self._route_lanes = route_lane_set(self.cutter.index, edges)
        if self._route_edges is None:
            raise DriftError("the first observation needs the ego's SUMO id (its route)")
        return self._route_edges

    def _sumo_lane(self, frame: AgentFrame, ego_id: str | None) -> str | None:
        """The planner's ego's SUMO lane in ``frame``: reactive mode only (a ghost has none)."""
        if self.ghost or ego_id is None or ego_id not in frame.names:
            return None
        return frame.lanes[frame.names.index(ego_id)]

    def _lane_hint(self, frame: AgentFrame, ego_id: str | None, pose: np.ndarray) -> str:
        """The map lane ``starting_lane`` searches around: the ego's SUMO lane mapped to the map
        as the cutter does (``start_lane``), or for a ghost the lane under its front bumper."""
        mapped = self.cutter.index.lane_of_sumo.get(self._sumo_lane(frame, ego_id) or "")
        if mapped:
            return mapped
        # a ghost, or the live ego off every lane (moveToXY's free placement gives lane "")
        return lane_under_front(self.layers, pose, self._route_lanes)

    def _current_edge(self, frame: AgentFrame, ego_id: str | None, hints: list[str]) -> str | None:
        """The SUMO edge the route counts from: the ego's edge; inside a junction, the edge its
        lane leads to. The cutter takes the edge of the first non-internal lane of the next 5 s,
        which a live scene cannot see: the two differ when the logged ego stays in a junction
        for 5 s (the cutter then counts from the route's start) or crosses an edge shorter than
        one step (6 of the 30 scenes of the tests' DRT cache; their commands agreed)."""
        name = self._sumo_lane(frame, ego_id)
        if name is not None and name and not name.startswith(":"):
            return name.rsplit("_", 1)[0]
        lane_id = self.cutter.index.lane_of_sumo.get(name, "") if name else hints[-1]
        lane = self.layers.lanes.get(lane_id)
        if lane is None:
            return None
        block = lane.roadblock_id
        if block not in self._edge_of_roadblock and lane.outgoing:  # a connector: where it leads
            block = self.layers.lanes[lane.outgoing[0]].roadblock_id
        return self._edge_of_roadblock.get(block)

    def _agents(
        self, frame: AgentFrame, ego_id: str | None, ego_xy: np.ndarray
    ) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
        """SceneCutter.agents_at on a live frame: everyone but the ego within the radius."""
        state = frame.state
        keep = np.array([name != ego_id for name in frame.names], dtype=bool) & (
            np.hypot(state[:, 0] - ego_xy[0], state[:, 1] - ego_xy[1]) < self.agent_radius
        )
        boxes, velocity, types = boxes_from_states(state[keep], frame.dims[keep], frame.kind[keep])
        return [n for n, k in zip(frame.names, keep, strict=True) if k], boxes, velocity, types

    def _light_rows(
        self, frames: list[AgentFrame], lights: list[list[str]] | None
    ) -> list[list[str]]:
        if lights is not None:
            if len(lights) != HISTORY_STATES:
                raise DriftError(f"{len(lights)} light-state rows, need 16 (−1.5 … 0 s)")
            return [list(row) for row in lights]
        return [frames[i // FRAME_STEPS].tl_states for i in range(HISTORY_STATES)]

    def _forget_before(self, step: int) -> None:
        for key in [k for k in self._rendered if k[0] < step]:
            del self._rendered[key]


def lane_under_front(layers: MapLayers, pose: np.ndarray, route_lanes: set[str]) -> str:
    """The map lane a SUMO vehicle at rear-axle ``pose`` would be on, for a ghost ego (no SUMO
    lane): route lanes within MATCH_RADIUS_M of its front bumper (SUMO's position) first, then
    lanes containing the bumper, then the one whose baseline passes nearest (SUMO moves a
    vehicle along its lane's shape), then the smallest heading error there; "" when no lane is
    that near. Route lanes first: inside a junction the connectors overlap, and SUMO keeps a
    vehicle on its route's connector."""
    front = pose[:2] + EGO_FRONT_LENGTH * np.array([np.cos(pose[2]), np.sin(pose[2])])
    near = layers.patch(front, MATCH_RADIUS_M).lanes
    point = Point(front)
    best, best_key = "", (True, np.inf, np.inf, np.inf)
    for lane_id, lane in near.items():
        line = lane.centerline
        k = int(np.argmin(np.linalg.norm(line - front, axis=1)))
        error = abs(float(wrap_angle(polyline_headings(line)[k] - pose[2])))
        key = (
            lane_id not in route_lanes,
            Polygon(lane.polygon).distance(point),
            LineString(line).distance(point) if len(line) > 1 else np.inf,
            error,
        )
        if key < best_key:
            best, best_key = lane_id, key
    return best


def route_lane_set(index: NetworkIndex, edges: list[str]) -> set[str]:
    """Every map lane and lane connector along the SUMO route ``edges``."""
    blocks = [index.roadblock_of_edge[e] for e in edges if e in index.roadblock_of_edge]
    blocks += [
        rbc
        for pair in pairwise(edges)
        if (rbc := index.roadblock_connector_of.get(pair)) is not None
    ]
    return {lane for rb in blocks for lane in index.layers.roadblocks[rb].lane_ids}
