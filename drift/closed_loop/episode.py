"""One closed-loop episode: a planner drives a scene's ego in its re-simulated SUMO run.

The scene's simulation is re-run exactly as its build ran it (provenance.py) up to the scene's
current step. From there, for ``seconds`` (default 15) or until the ego's route ends:
- every 0.5 s (a decision) the planner gets the live scene and its camera frames, made from the
  live state as the scene builder makes them (observe.py);
- between decisions the plan is tracked at 10 Hz with the scorer's LQR and kinematic bicycle
  (track.py, navsim.md §3.2);
- ``reactive``: the ego is moved in SUMO to each tracked pose (``moveToXY``), so the other
  vehicles, pedestrians and signals react to it as SUMO's models do;
- ``log-replay``: SUMO runs the original simulation untouched, its own ego included, and the
  planner's ego is a ghost the others do not see (NAVSIM's non-reactive setting, navsim.md §3).

A planner that raises, or returns a non-finite or mis-shaped plan, ends the episode with the
``planner_error`` reason and its message; the run goes on (planners.py ``check_plan``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from drift.closed_loop.frames import AgentFrame
from drift.closed_loop.planners import Decision, EpisodePlanner, check_plan
from drift.data.scene import NUM_PAST_STATES, Scene
from drift.errors import DriftError

MODES = ("reactive", "log-replay")
DECISION_STEPS = 5  # a decision every 0.5 s of 0.1 s steps (NAVSIM's 2 Hz planning)
# decision rates (Hz) a run may ask for: a whole number of 0.1 s steps that divides 0.5 s.
# 2 is NAVSIM's (the open-loop scorer tracks one plan for 4 s); nuPlan's closed loop replans at
# 10 Hz, every simulation step (nuplan-devkit simulation_time_controller, 0.1 s interval)
DECISION_HZ = (2.0, 5.0, 10.0)
HISTORY_FRAMES = (-15, -10, -5, 0)  # the 4 camera frames' steps relative to now (−1.5 … 0 s)
DEFAULT_SECONDS = 15.0
LOG_AFTER_EPISODE_S = 6.0  # the 4 s plan horizon (navsim.md §1.4) + 2 s margin


def build_request(cache: Any) -> dict:
    """The cache's build.json: the source, its config and the image width the scenes were
    built with (what a re-simulation and a re-render need)."""
    path = Path(cache.root) / "build.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DriftError(f"{path}: cannot read the build request ({type(exc).__name__}); "
                         "closed loop re-simulates a cache from it") from None  # fmt: skip


def driven_history(scene: Scene) -> np.ndarray:
    """(16, 11) the scene's logged ego states of −1.5 … 0 s as scorer state vectors: what the
    ego had driven at the takeover."""
    from drift.closed_loop.track import state_vectors

    return state_vectors(scene.ego_states[: NUM_PAST_STATES + 1])


def _as_scene_states(rows: list[np.ndarray]) -> np.ndarray:
    """Driven states as a scene states them: the tracker's kinematic bicycle keeps AY at 0, a
    scene's lateral acceleration is speed × yaw rate (SceneCutter.ego_states)."""
    from drift.scoring.constants import ANGULAR_VELOCITY, AY, VX

    out = np.array(rows, dtype=np.float64)
    tracked = out[:, AY] == 0.0
    out[tracked, AY] = out[tracked, VX] * out[tracked, ANGULAR_VELOCITY]
    return out


def logged_states(cutter: Any, agent: int) -> np.ndarray:
    """(n, 11) the logged vehicle's scorer states over all its rows (the scene cutter's ego
    states, yaw rate from the heading): what log playback drives."""
    from drift.closed_loop.track import STEP_S, state_vectors
    from drift.scoring.constants import ANGULAR_VELOCITY, HEADING

    out = state_vectors(cutter.ego_states(agent, cutter.agent_rows[agent], context=True))
    if len(out) > 1:
        out[:, ANGULAR_VELOCITY] = np.gradient(np.unwrap(out[:, HEADING]), STEP_S)
    return out


def decision_steps(decision_hz: float) -> int:
    """0.1 s steps between two decisions at ``decision_hz`` (one of DECISION_HZ)."""
    if float(decision_hz) not in DECISION_HZ:
        raise DriftError(f"closed loop: decision rate {decision_hz:g} Hz; use one of "
                         f"{', '.join(f'{hz:g}' for hz in DECISION_HZ)}")  # fmt: skip
    return int(round(10.0 / float(decision_hz)))


def driven_rows(planner: EpisodePlanner, tracker: str, state: np.ndarray, plan: np.ndarray,
                decision: Decision) -> np.ndarray:  # fmt: skip
    """(6, 11) the next 0.5 s driven from ``state`` along ``plan`` by ``tracker``: the LQR, or
    perfect tracking (the planner's own 10 Hz trajectory where it has one, e.g. log playback)."""
    from drift.closed_loop.track import perfect_track, track_plan

    if tracker == "lqr":
        return track_plan(state, plan)
    if hasattr(planner, "trajectory"):
        return planner.trajectory(decision, state)
    return perfect_track(state, plan)


def run_episode(
    cache: Any,
    token: str,
    planner: EpisodePlanner,
    mode: str = "reactive",
    seconds: float = DEFAULT_SECONDS,
    seed: int = 0,
    tracker: str | None = None,
    decision_hz: float = 2.0,
) -> Any:
    """The :class:`EpisodeRecord` (metrics.py) of ``planner`` driving scene ``token``;
    ``tracker`` lqr | perfect (track.py), None for the planner's default (the LQR but for the
    logged human's log playback); ``decision_hz`` one of DECISION_HZ: the planner is asked every
    ``decision_steps(decision_hz)`` steps and the first that many steps of its tracked plan are
    driven (at 2 Hz, NAVSIM's, every plan is tracked 0.5 s)."""
    from drift.closed_loop.metrics import EpisodeRecord, red_connectors
    from drift.closed_loop.observe import LiveObserver, frame_box_dicts
    from drift.closed_loop.provenance import resolve
    from drift.closed_loop.sumo_run import LiveSim
    from drift.closed_loop.track import TRACKERS, initial_state
    from drift.data.synth.camera import CameraModel

    if mode not in MODES:
        raise DriftError(f"closed loop: mode {mode!r}; use one of {', '.join(MODES)}")
    tracker = tracker or getattr(planner, "default_tracker", "lqr")
    if tracker not in TRACKERS:
        raise DriftError(f"closed loop: tracker {tracker!r}; use one of {', '.join(TRACKERS)}")
    every = decision_steps(decision_hz)
    scene = cache.scene(token)
    # the log as far as the episode reads it: its steps, the last plan's 4 s of logged future
    # (logged_human) and a margin for the tracks' central differences
    ref, log, cutter = resolve(cache, token, seconds + LOG_AFTER_EPISODE_S)
    layers = cache.map(scene.map_name)
    request = build_request(cache)
    camera = CameraModel.cam_f0(int(request["image_width"]))
    reactive = mode == "reactive"
    observer = LiveObserver(scene, cutter, layers, camera, ghost=not reactive,
                            agent_radius=float(request["source_config"]["agent_radius_m"]))  # fmt: skip
    steps = int(round(seconds / 0.1))
    decisions = math.ceil(steps / every)
    agent = log.agent_names.index(ref.ego_id)
    track = cutter.rear_axle_track(agent)  # the logged ego's rear axle, a row per 0.1 s step
    first_step = int(log.row_step[cutter.agent_rows[agent][0]])
    logged = logged_states(cutter, agent)
    follows_log = bool(getattr(planner, "follows_log", False))  # planners.py LoggedHuman
    states = [row for row in driven_history(scene)]
    boxes: list[list[dict]] = []
    red: list[set[str]] = []
    plans: list[np.ndarray] = []
    end_reason, error = "time", ""
    with LiveSim(ref, request["source_config"], extra_s=seconds + 1.0) as sim:
        frames: dict[int, AgentFrame] = {}
        # the history of a decision off the 0.5 s grid starts off it too: every step's frame
        before = HISTORY_FRAMES if every == DECISION_STEPS else range(HISTORY_FRAMES[0], 1)
        for offset in before:
            sim.step_to(ref.step + offset)
            frames[ref.step + offset] = sim.frame()
        if reactive:
            sim.take_over(ref.ego_id)
        state = initial_state(scene)
        step = ref.step
        # row 0 of the episode is the takeover: the others' boxes and red lights of now
        boxes.append(frame_box_dicts(frames[step], ref.log_name, ref.ego_id))
        red.append(red_connectors(cutter, frames[step]))
        for index in range(decisions):
            history = [frames[step + offset] for offset in HISTORY_FRAMES]
            live, images = observer.observe(_as_scene_states(states[-16:]), history, ref.ego_id)
            decision = Decision(index, step, layers, track, first_step, logged)
            try:
                plan = check_plan(planner.plan(live, images, decision))
            except Exception as exc:  # any planner fault ends this episode, not the run
                end_reason, error = "planner_error", f"{type(exc).__name__}: {exc}".strip()
                break
            plans.append(plan)
            tracked = driven_rows(planner, tracker, state, plan, decision)
            for row in tracked[1 : every + 1]:
                if follows_log and step + 1 - first_step >= len(track):
                    end_reason = "log_end"  # the logged ego has no later row: it arrived
                    break
                if reactive:
                    if not sim.ego_present(ref.ego_id):
                        end_reason = "route_end"
                        break
                    sim.place(ref.ego_id, *row[:3])
                sim.step()
                step += 1
                frame = sim.frame()
                states.append(row)
                boxes.append(frame_box_dicts(frame, ref.log_name, ref.ego_id))
                red.append(red_connectors(cutter, frame))
                if (step - ref.step) % math.gcd(every, DECISION_STEPS) == 0:
                    frames[step] = frame  # a later decision's history may use it
                if len(boxes) > steps:
                    break
            if end_reason != "time" or len(boxes) > steps:
                break
            state = tracked[every]
    driven = np.asarray(states[NUM_PAST_STATES:])  # from the takeover on (row 0 = now)
    human_rows = np.arange(len(driven)) + (ref.step - first_step)
    human = track[np.minimum(human_rows, len(track) - 1)]
    return EpisodeRecord(
        token=token, planner=planner.name, mode=mode, seed=int(seed), states=driven,
        boxes=boxes, red_connectors=red, route_lane_ids=list(scene.route_lane_ids),
        human_states=human, plans=np.asarray(plans).reshape(-1, 8, 3), end_reason=end_reason,
        error=error, tracker=tracker, decision_hz=float(decision_hz),
    )  # fmt: skip


def write_episode(path: Path, summary: dict) -> None:
    """One episode's metrics, atomically (a killed run resumes at the first missing file)."""
    from drift.data.atomic import atomic_write_bytes

    atomic_write_bytes(path, (json.dumps(summary, indent=1, sort_keys=True) + "\n").encode())
