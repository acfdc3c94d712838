"""Tracking a plan between two decisions with the scorer's own LQR + kinematic bicycle.

Closed loop drives the ego with exactly the controller NAVSIM scores an open-loop plan with
(navsim.md §3.2–3.3, drift/scoring/reference/simulation.py): at each decision the (8, 3) plan is
turned into the tracker's 4 s reference (``agent_proposal_states``), the LQR tracker and bicycle
are run over it (``simulate_proposals``), and the first 0.5 s (5 steps at 10 Hz) are driven. The
next decision starts from the last driven state, steering angle, acceleration and yaw rate
included, so the controller's filter state carries over as it would in one long simulation.

At the first decision this is the scorer's simulation of the same plan, bit for bit over the
first 0.5 s when ``time_us`` is the scene's timestamp (tests/test_closed_loop_track.py).
"""

from __future__ import annotations

import numpy as np

from drift.data.scene import CURRENT_FRAME, Scene
from drift.errors import DriftError
from drift.scoring.constants import AX, AY, HEADING, STATE_SIZE, VX, VY, X, Y
from drift.scoring.metric_cache import ego_state_vector
from drift.scoring.reference.simulation import (
    agent_proposal_states,
    local_to_global_poses,
    simulate_proposals,
)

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
