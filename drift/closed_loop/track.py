"""Tracking a plan between two decisions with the scorer's own LQR + kinematic bicycle.

Closed loop drives the ego with exactly the controller NAVSIM scores an open-loop plan with
(navsim.md §3.2–3.3, drift/scoring/reference/simulation.py): at each decision the (8, 3) plan is
turned into the tracker's 4 s reference (``agent_proposal_states``), the LQR tracker and bicycle
are run over it (``simulate_proposals``), and the first 0.5 s (5 steps at 10 Hz) are driven. The
next decision starts from the last driven state, steering angle, acceleration and yaw rate
included, so the controller's filter state carries over as it would in one long simulation.

At the first decision this is the scorer's simulation of the same plan, bit for bit over the
first 0.5 s when ``time_us`` is the scene's timestamp (tests/test_closed_loop_track.py).

``perfect`` tracking (:func:`perfect_track`, nuPlan's PerfectTrackingController) moves the ego
exactly along the plan instead, sampled at 10 Hz: what a plan is worth without the controller's
lag. It is the logged human's default (log playback, drift/closed_loop/planners.py), since the
LQR lags a logged braking or turn by up to 2 m over 15 s and turns the human's own path into
infractions it never had (docs/closed_loop.md).
"""

from __future__ import annotations

import numpy as np

from drift.data.scene import CURRENT_FRAME, Scene
from drift.errors import DriftError
from drift.scoring.constants import ANGULAR_VELOCITY, AX, AY, HEADING, STATE_SIZE, VX, VY, X, Y
from drift.scoring.metric_cache import ego_state_vector
from drift.scoring.reference.simulation import (
    agent_proposal_states,
    local_to_global_poses,
    simulate_proposals,
)

TRACKERS = ("lqr", "perfect")
STEP_S = 0.1  # navsim.md §3.1: 10 Hz
PLAN_INTERVAL_S = 0.5  # navsim.md §1.4: 8 poses at 0.5 s
PLAN_POSES = 8  # navsim.md §1.4
DECISION_STEPS = 5  # 0.5 s of 0.1 s steps between two decisions (NAVSIM's 2 Hz planning)


def initial_state(scene: Scene) -> np.ndarray:
    """(11,) the scorer's ego state at the scene's current frame, as ``metric_cache.from_scene``
    builds it: rear-axle pose, the cached (float32) velocity and acceleration, steering 0."""
    return ego_state_vector(
        scene.ego_pose, scene.ego_velocity[CURRENT_FRAME], scene.ego_acceleration[CURRENT_FRAME]
    )


def state_vectors(ego_states: np.ndarray) -> np.ndarray:
    """(n, 7) scene ego states (x, y, heading, vx, vy, ax, ay; rear axle) -> (n, 11) scorer state
    vectors with steering, steering rate, yaw rate and yaw acceleration 0."""
    ego_states = np.asarray(ego_states, dtype=np.float64)
    if ego_states.ndim != 2 or ego_states.shape[1] != 7:
        raise DriftError(f"ego states of shape {ego_states.shape}; expected (n, 7)")
    out = np.zeros((len(ego_states), STATE_SIZE), dtype=np.float64)
    out[:, [X, Y, HEADING, VX, VY, AX, AY]] = ego_states
    return out


def track_plan(state: np.ndarray, plan_local: np.ndarray, time_us: int = 0) -> np.ndarray:
    """(6, 11) the ego driven along ``plan_local`` for 0.5 s at 10 Hz; row 0 is ``state``.

    state (11,) rear-axle scorer state (the previous call's last row, or :func:`initial_state`);
    plan_local (8, 3) poses at 0.5 … 4.0 s in the frame of ``state``. The whole 4 s reference is
    tracked (the tracker's velocity and curvature fits see the whole plan, as in the scorer) and
    the first 5 steps are kept. ``time_us``: the decision's timestamp, which only moves the
    scorer's integer-µs sampling (navsim.md §3.2); the scene's ``timestamp_us`` at the first
    decision reproduces the scorer's simulation exactly.
    """
    state = np.asarray(state, dtype=np.float64)
    plan = np.asarray(plan_local, dtype=np.float64)
    if state.shape != (STATE_SIZE,):
        raise DriftError(f"tracker state of shape {state.shape}; expected ({STATE_SIZE},)")
    if plan.shape != (PLAN_POSES, 3):
        raise DriftError(f"plan of shape {plan.shape}; expected ({PLAN_POSES}, 3) local poses")
    if not (np.isfinite(state).all() and np.isfinite(plan).all()):
        raise DriftError("tracker: the state or the plan holds NaN or inf")
    poses = local_to_global_poses(plan, state[[X, Y, HEADING]])
    reference = agent_proposal_states(state, int(time_us), poses, PLAN_INTERVAL_S)
    return simulate_proposals(reference[None], state)[0, : DECISION_STEPS + 1]


def poses_to_states(poses: np.ndarray, first: np.ndarray) -> np.ndarray:
    """(n, 11) scorer states along global (n, 3) rear-axle poses at 0.1 s steps, row 0 = the
    state ``first``: body-frame velocity and acceleration and the yaw rate by finite differences
    (backward, so row k uses only rows ≤ k), steering 0 (no bicycle behind the motion)."""
    poses = np.asarray(poses, dtype=np.float64)
    out = np.zeros((len(poses), STATE_SIZE))
    out[0] = first
    heading = np.unwrap(poses[:, 2])
    for k in range(1, len(poses)):
        d = (poses[k, :2] - poses[k - 1, :2]) / STEP_S
        c, s = np.cos(poses[k, 2]), np.sin(poses[k, 2])
        out[k, [X, Y, HEADING]] = poses[k]
        out[k, VX], out[k, VY] = c * d[0] + s * d[1], -s * d[0] + c * d[1]
        out[k, AX] = (out[k, VX] - out[k - 1, VX]) / STEP_S
        out[k, ANGULAR_VELOCITY] = (heading[k] - heading[k - 1]) / STEP_S
        out[k, AY] = out[k, VX] * out[k, ANGULAR_VELOCITY]
    return out


def perfect_track(state: np.ndarray, plan_local: np.ndarray) -> np.ndarray:
    """(6, 11) the ego moved exactly along ``plan_local`` for 0.5 s at 10 Hz; row 0 is ``state``.

    The plan's poses (now, 0.5 … 4.0 s) are interpolated linearly in x, y and unwrapped heading,
    as nuPlan's InterpolatedTrajectory samples a plan for its PerfectTrackingController."""
    state = np.asarray(state, dtype=np.float64)
    plan = np.asarray(plan_local, dtype=np.float64)
    if state.shape != (STATE_SIZE,) or plan.shape != (PLAN_POSES, 3):
        raise DriftError(f"perfect tracking: state {state.shape}, plan {plan.shape}; expected "
                         f"({STATE_SIZE},) and ({PLAN_POSES}, 3)")  # fmt: skip
    poses = np.concatenate([state[None, [X, Y, HEADING]],
                            local_to_global_poses(plan, state[[X, Y, HEADING]])])  # fmt: skip
    poses[:, 2] = np.unwrap(poses[:, 2])
    knots = PLAN_INTERVAL_S * np.arange(PLAN_POSES + 1)
    times = STEP_S * np.arange(DECISION_STEPS + 1)
    sampled = np.column_stack([np.interp(times, knots, poses[:, i]) for i in range(3)])
    return poses_to_states(sampled, state)
