"""NAVSIM's PDM trajectory simulation: interpolation, LQR tracker and kinematic bicycle (navsim.md §3.2–3.3).

A numpy re-implementation of
- nuPlan ``InterpolatedTrajectory`` / ``relative_to_absolute_poses`` and NAVSIM ``transform_trajectory`` /
  ``get_trajectory_as_array`` (navsim.md §3.2);
- NAVSIM ``PDMSimulator`` = ``BatchLQRTracker`` (with the velocity / curvature least-squares fits of
  ``batch_lqr_utils``) + ``BatchKinematicBicycleModel`` (navsim.md §3.3).

The floating-point steps mirror the official code (same operation order, ``np.linalg.pinv`` solutions,
integer-µs sample times, ``np.unwrap`` + ``principal_value`` for interpolated headings, ``arctan2`` wraps in
the tracker, ``principal_value`` in the bicycle model), so the results agree with NAVSIM's own arrays
(tests/data/golden) to ~1e-12; what is left is LAPACK's SVD inside pinv. Everything is vectorised over the proposal axis P; only the 40-step time loop is in Python.

State arrays have 11 columns (``drift.scoring.constants``: X … ANGULAR_ACCELERATION), rear-axle quantities.

Why over 400 lines: it is one port of one official pipeline (interpolation, least-squares
profiles, LQR tracker, bicycle model), kept whole so it reads against NAVSIM's files step by step.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from drift.data.geometry import principal_value, wrap_angle
from drift.scoring.constants import (
    ANGULAR_ACCELERATION,
    ANGULAR_VELOCITY,
    AX,
    AY,
    DT,
    HEADING,
    NUM_PROPOSAL_STATES,
    STATE_SIZE,
    STEERING_ANGLE,
    STEERING_RATE,
    VX,
    VY,
    WHEEL_BASE,
    X,
    Y,
)

# navsim.md §3.3: BatchLQRTracker defaults
LQR_Q_LONGITUDINAL = 10.0  # navsim.md §3.3: q_longitudinal [10]
LQR_R_LONGITUDINAL = 1.0  # navsim.md §3.3: r_longitudinal [1]
# navsim.md §3.3: q_lateral = diag(1, 10, 0) for (lateral error, heading error, steering angle)
LQR_Q_LATERAL = (1.0, 10.0, 0.0)
LQR_R_LATERAL = 1.0  # navsim.md §3.3: r_lateral [1]
TRACKING_HORIZON = 10  # navsim.md §3.3: tracking horizon, steps
JERK_PENALTY = 1e-4  # navsim.md §3.3: velocity fit, λ_j on ‖D a‖²
CURVATURE_RATE_PENALTY = 1e-2  # navsim.md §3.3: curvature fit, Q = 1e-2·I
INITIAL_CURVATURE_PENALTY = 1e-10  # navsim.md §3.3: curvature fit, Q[κ₀, κ₀]
STOPPING_PROPORTIONAL_GAIN = 0.5  # navsim.md §3.3: stopping P-gain
STOPPING_VELOCITY = 0.2  # navsim.md §3.3: stopping velocity, m/s

# navsim.md §3.3: BatchKinematicBicycleModel defaults
MAX_STEERING_ANGLE = np.pi / 3  # navsim.md §3.3: max steer π/3
ACCEL_TIME_CONSTANT = 0.2  # navsim.md §3.3: acceleration low-pass time constant, s
STEERING_ANGLE_TIME_CONSTANT = 0.05  # navsim.md §3.3: steering-angle low-pass time constant, s

# navsim.md §3.3: the bicycle integrates over TimePoint differences: 100000 µs → time_us * 1e-6 s
_DT_US = int(DT * int(1e6))  # nuPlan TimeDuration.from_s
_SAMPLING_TIME_S = _DT_US * 1e-6  # TimePoint.time_s (0.09999999999999999)

# navsim.md §3.2: InterpolatedTrajectory interpolates these EgoState fields linearly; steering rate,
# angular velocity and angular acceleration are not part of the split state and come back as 0.
LINEAR_COLUMNS = np.array([X, Y, VX, VY, AX, AY, STEERING_ANGLE])


_accumulate = np.add.accumulate  # np.cumsum without its Python wrapper: a left-to-right running sum


# ---------------------------------------------------------------------------------------------------------
# navsim.md §3.2: trajectory conversion and interpolation
# ---------------------------------------------------------------------------------------------------------


def local_to_global_poses(poses_local: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """nuPlan ``relative_to_absolute_poses`` (navsim.md §3.2).

    poses_local (N, 3) poses (x, y, heading) relative to ``origin`` (3,) global (x, y, heading)
    -> (N, 3) global poses; headings come from arctan2 of the composed rotation (in (-π, π]).
    """
    poses = np.asarray(poses_local, dtype=np.float64).reshape(-1, 3)
    origin = np.asarray(origin, dtype=np.float64)
    relative = _pose_matrices(poses)
    origin_matrix = _pose_matrices(origin[None])[0]
    absolute = origin_matrix @ relative
    return np.stack(
        [absolute[:, 0, 2], absolute[:, 1, 2], np.arctan2(absolute[:, 1, 0], absolute[:, 0, 0])],
        axis=-1,
    )


def _pose_matrices(poses: np.ndarray) -> np.ndarray:
    """nuPlan ``matrix_from_pose`` for (N, 3) poses -> (N, 3, 3)."""
    cos, sin = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    matrices = np.zeros((len(poses), 3, 3), dtype=np.float64)
    matrices[:, 0, 0], matrices[:, 0, 1], matrices[:, 0, 2] = cos, -sin, poses[:, 0]
    matrices[:, 1, 0], matrices[:, 1, 1], matrices[:, 1, 2] = sin, cos, poses[:, 1]
    matrices[:, 2, 2] = 1.0
    return matrices


def interpolate_states(
    times_us: np.ndarray, states: np.ndarray, sample_times_us: np.ndarray
) -> np.ndarray:
    """nuPlan ``InterpolatedTrajectory.get_state_at_times`` on state arrays (navsim.md §3.2).

    Linear in time (scipy ``interp1d`` arithmetic: slope·(t − t_lo) + y_lo) over x, y, vx, vy, ax, ay and
    steering angle; heading is linear after ``np.unwrap`` and wrapped back with nuPlan ``principal_value``.
    Steering rate, angular velocity and angular acceleration are not interpolated: an EgoState rebuilt from
    the split state has them at 0, so those columns are 0. Sample times are clipped to
    [times_us[0], times_us[-1]] (as ``get_trajectory_as_array`` does).

    times_us (M,) int64 increasing, states (M, 11), sample_times_us (S,) int64 -> (S, 11).
    """
    times = np.asarray(times_us, dtype=np.int64)
    states = np.asarray(states, dtype=np.float64)
    samples = np.clip(np.asarray(sample_times_us, dtype=np.int64), times[0], times[-1])

    hi = np.clip(np.searchsorted(times, samples), 1, len(times) - 1)
    lo = hi - 1
    span = (times[hi] - times[lo]).astype(np.float64)[:, None]
    offset = (samples - times[lo]).astype(np.float64)[:, None]

    linear = states[:, LINEAR_COLUMNS]
    headings = np.unwrap(states[:, HEADING])[:, None]

    out = np.zeros((len(samples), STATE_SIZE), dtype=np.float64)
    out[:, LINEAR_COLUMNS] = (linear[hi] - linear[lo]) / span * offset + linear[lo]
    heading = (headings[hi] - headings[lo]) / span * offset + headings[lo]
    out[:, HEADING] = principal_value(heading[:, 0])
    return out


def proposal_sample_times_us(
    initial_time_us: int, num_states: int = NUM_PROPOSAL_STATES, dt: float = DT
) -> np.ndarray:
    """NAVSIM ``get_trajectory_as_array`` sample times (navsim.md §3.2), before clipping.

    t₀ + arange(0, horizon + dt, dt) in float seconds (t₀ = time_us·1e-6, horizon = (num_states−1)·dt),
    converted with int(t·1e6), i.e. truncated -> (num_states,) int64.
    """
    horizon = (num_states - 1) * dt  # TrajectorySampling.time_horizon = num_poses * interval_length
    times_s = np.arange(0.0, horizon + dt, dt)
    times_s += int(initial_time_us) * 1e-6
    return (times_s * 1e6).astype(np.int64)[:num_states]


def agent_proposal_states(
    initial_state: np.ndarray,
    initial_time_us: int,
    poses_global: np.ndarray,
    interval_s: float,
    num_states: int = NUM_PROPOSAL_STATES,
    dt: float = DT,
) -> np.ndarray:
    """The agent trajectory as simulator input (navsim.md §3.2, ``transform_trajectory``).

    The N global poses become states with zero velocity / acceleration / steering at nuPlan
    ``_get_fixed_timesteps`` times (arange(0, N·Δ, Δ) + Δ + t₀ in float seconds, then int(t·1e6) µs),
    the initial state is prepended at t₀, and the result is sampled at :func:`proposal_sample_times_us`.

    initial_state (11,), initial_time_us int, poses_global (N, 3), interval_s Δ -> (num_states, 11).
    """
    poses = np.asarray(poses_global, dtype=np.float64).reshape(-1, 3)
    num_poses = len(poses)
    timesteps_s = np.arange(0.0, num_poses * interval_s, interval_s) + interval_s
    timesteps_s += int(initial_time_us) * 1e-6
    pose_times_us = (timesteps_s * 1e6).astype(np.int64)[:num_poses]

    knots = np.zeros((num_poses + 1, STATE_SIZE), dtype=np.float64)
    knots[0] = np.asarray(initial_state, dtype=np.float64)
    knots[1:, [X, Y, HEADING]] = poses
    times_us = np.concatenate([[int(initial_time_us)], pose_times_us])
    return interpolate_states(
        times_us, knots, proposal_sample_times_us(initial_time_us, num_states, dt)
    )


def reference_proposal_states(
    pdm_times_us: np.ndarray,
    pdm_states: np.ndarray,
    initial_time_us: int,
    num_states: int = NUM_PROPOSAL_STATES,
    dt: float = DT,
) -> np.ndarray:
    """The cached PDM-Closed trajectory as simulator input (navsim.md §3.1 step 3).

    pdm_times_us (M,) int64 (51 states at 0.1 s), pdm_states (M, 11), sampled at
    :func:`proposal_sample_times_us` -> (num_states, 11).
    """
    return interpolate_states(
        pdm_times_us, pdm_states, proposal_sample_times_us(initial_time_us, num_states, dt)
    )


def ego_state_array(ego_state: Mapping[str, Any]) -> np.ndarray:
    """NAVSIM ``ego_state_to_state_array`` for an EgoState given as a mapping (navsim.md §3.3).

    Keys: rear_axle (x, y, heading), rear_axle_velocity_2d, rear_axle_acceleration_2d, tire_steering_angle
    and optionally tire_steering_rate, angular_velocity, angular_acceleration (default 0) -> (11,).
    """
    state = np.zeros(STATE_SIZE, dtype=np.float64)
    state[[X, Y, HEADING]] = ego_state["rear_axle"]
    state[[VX, VY]] = ego_state["rear_axle_velocity_2d"]
    state[[AX, AY]] = ego_state["rear_axle_acceleration_2d"]
    state[STEERING_ANGLE] = ego_state["tire_steering_angle"]
    state[STEERING_RATE] = ego_state.get("tire_steering_rate", 0.0)
    state[ANGULAR_VELOCITY] = ego_state.get("angular_velocity", 0.0)
    state[ANGULAR_ACCELERATION] = ego_state.get("angular_acceleration", 0.0)
    return state


def ego_states_arrays(ego_states: Sequence[Mapping[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    """A trajectory of EgoState mappings (with ``time_us``) -> times_us (M,) int64 and states (M, 11)."""
    times = np.array([int(s["time_us"]) for s in ego_states], dtype=np.int64)
    return times, np.stack([ego_state_array(s) for s in ego_states])


# ---------------------------------------------------------------------------------------------------------
# navsim.md §3.3: velocity and curvature fits (batch_lqr_utils)
# ---------------------------------------------------------------------------------------------------------


def _profile(initial: np.ndarray, derivatives: np.ndarray, dt: float) -> np.ndarray:
    """``_generate_profile_from_initial_condition_and_derivatives``: (P,), (P, K) -> (P, K+1)."""
    cumsum = np.cumsum(derivatives * dt, axis=-1)
    return initial[..., None] + np.pad(cumsum, [(0, 0), (1, 0)], mode="constant")


def _banded_difference_matrix(rows: int) -> np.ndarray:
    banded = np.zeros((rows, rows + 1), dtype=np.float64)
    eye = np.eye(rows, dtype=np.float64)
    banded[:, 1:] = eye
    banded[:, :-1] = -eye
    return banded


def _velocity_regularizer(num_displacements: int) -> np.ndarray:
    """λ_j·RᵀR with R = [0 | D], D the (M−2)×(M−1) first difference (navsim.md §3.3)."""
    banded = _banded_difference_matrix(num_displacements - 2)
    reg = np.block([np.zeros((len(banded), 1)), banded])
    return JERK_PENALTY * (reg.T @ reg)


def _curvature_regularizer(num_displacements: int) -> np.ndarray:
    reg = CURVATURE_RATE_PENALTY * np.eye(num_displacements)
    reg[0, 0] = INITIAL_CURVATURE_PENALTY
    return reg


def _velocity_system(
    xy_displacements: np.ndarray, headings: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Design matrix A (P, 2M, M) and targets y (P, 2M) of the velocity fit: displacement_k ≈
    dt·v_k·(cos θ_k, sin θ_k) with v_k = v₀ + dt·Σ_{i<k} a_i (navsim.md §3.3)."""
    batch, num = headings.shape
    y = xy_displacements.reshape(batch, -1)
    column = np.empty((batch, 2 * num), dtype=np.float64)
    column[:, 0::2] = np.cos(headings)
    column[:, 1::2] = np.sin(headings)
    a = np.repeat(column[..., None] * dt**2, num, axis=2)
    a[..., 0] = column * dt
    a[:, np.repeat(np.triu(np.ones((num, num), dtype=bool), k=1), 2, axis=0)] = 0.0
    return a, y


def _curvature_system(velocity_profile: np.ndarray, dt: float) -> np.ndarray:
    """Design matrix (P, M, M) of the curvature fit Δθ_k ≈ dt·v_k·κ_k (navsim.md §3.3)."""
    batch, num = velocity_profile.shape
    a = np.repeat(np.tri(num, dtype=np.float64)[None], batch, axis=0)
    a[:, :, 0] = velocity_profile * dt
    a[:, 1:, 1:] *= (velocity_profile * dt**2)[:, 1:, None]
    return a


def pinv_least_squares(a: np.ndarray, regularizer: np.ndarray, y: np.ndarray) -> np.ndarray:
    """NAVSIM's solution pinv(AᵀA + R)·Aᵀ·y, batched: (P, n, m), (m, m), (P, n) -> (P, m)."""
    a_t = a.transpose(0, 2, 1)
    return np.matmul(np.linalg.pinv(a_t @ a + regularizer) @ a_t, y[..., None])[..., 0]


def velocity_curvature_profiles(
    poses: np.ndarray,
    dt: float = DT,
    solve: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] = pinv_least_squares,
) -> tuple[np.ndarray, np.ndarray]:
    """``get_velocity_curvature_profiles_with_derivatives_from_poses`` (navsim.md §3.3).

    poses (P, N, 3) reference poses -> velocity profile (P, N−1) and curvature profile (P, N−1).
    ``solve(A, R, y)`` solves the regularised least squares (default: NAVSIM's pinv).
    """
    differences = np.diff(poses, axis=1)
    heading_displacements = wrap_angle(differences[..., 2])
    a, y = _velocity_system(differences[..., :2], poses[:, :-1, 2], dt)
    x = solve(a, _velocity_regularizer(a.shape[2]), y)
    velocity = _profile(x[:, 0], x[:, 1:], dt)
    a = _curvature_system(velocity, dt)
    x = solve(a, _curvature_regularizer(a.shape[2]), heading_displacements)
    return velocity, _profile(x[:, 0], x[:, 1:], dt)


# ---------------------------------------------------------------------------------------------------------
# navsim.md §3.3: PDMSimulator = BatchLQRTracker + BatchKinematicBicycleModel
# ---------------------------------------------------------------------------------------------------------


def _look_ahead(
    velocity_profile: np.ndarray, curvature_profile: np.ndarray, num_states: int, horizon: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-step reference look-ahead (BatchLQRTracker._compute_reference_velocity_and_curvature_profile):
    reference velocities (T-1, P), whether each is moving, and −κ over the horizon (T-1, P, H)."""
    num_profile = velocity_profile.shape[1]
    steps = np.arange(num_states - 1)
    reference_idx = np.minimum(steps + horizon, num_profile - 1)
    curvature_idx = np.minimum(steps[:, None] + np.arange(horizon)[None], reference_idx[:, None])
    reference_velocities = np.ascontiguousarray(velocity_profile[:, reference_idx].T)  # (T-1, P)
    reference_moving = ~(reference_velocities <= STOPPING_VELOCITY)
    # affine term g_k[1] = ((−v_k)·κ_k)·dt = (v_k·(−κ_k))·dt
    negative_curvatures = -curvature_profile[:, curvature_idx].transpose(1, 0, 2)  # (T-1, P, H)
    return reference_velocities, reference_moving, negative_curvatures


def _lateral_command(
    velocities: np.ndarray,
    negative_curvature: np.ndarray,
    errors: tuple[np.ndarray, np.ndarray, np.ndarray],
    terms: np.ndarray,
    b2_before: np.ndarray,
    b2_final: float,
) -> np.ndarray:
    """The lateral LQR command of one tracker step (navsim.md §3.3), linearised about the
    horizon's velocities (P, H); ``errors`` = (lateral error, heading error, steering angle);
    ``terms`` (P, 4, H) is a reused buffer. The 10-step composition is written as running sums."""
    dt = DT
    lateral_error, heading_error, steering = errors
    q_lateral_error, q_heading_error, q_steering = LQR_Q_LATERAL
    np.multiply(velocities, dt, out=terms[:, 0])
    np.divide(terms[:, 0], WHEEL_BASE, out=terms[:, 1])
    np.multiply(terms[:, 1], b2_before, out=terms[:, 2])
    np.multiply(np.multiply(velocities, negative_curvature), dt, out=terms[:, 3])
    sums = _accumulate(terms, axis=2)  # A[0,1], A[1,2], B[1], g[1] after each step
    nested = _accumulate(terms[:, 0:1, 1:] * sums[:, 1:, :-1], axis=2)[:, :, -1]
    a01, a12, b1, g1 = sums[:, :, -1].T
    a02, b0, g0 = nested.T

    error_0 = lateral_error + a01 * heading_error + a02 * steering + g0
    error_1 = wrap_angle(heading_error + a12 * steering + g1)
    bq_0, bq_1 = b0 * q_lateral_error, b1 * q_heading_error
    denominator = bq_0 * b0 + bq_1 * b1
    tail = bq_0 * error_0 + bq_1 * error_1
    if q_steering:
        bq_2 = b2_final * q_steering
        denominator = denominator + bq_2 * b2_final
        tail = tail + bq_2 * wrap_angle(steering)
    return (-1 / (denominator + LQR_R_LATERAL)) * tail


def _tracker_gains(horizon: int, dt: float) -> tuple[np.ndarray, np.ndarray, float]:
    """The step-independent tracker terms: the longitudinal gains indexed by "not stopping" and
    B₂ before each horizon step and after the horizon."""
    # Longitudinal one-step LQR (A = 1, B = H·dt, g = 0): accel = ((−1/(B·q·B + r))·B·q)·(v − v_ref).
    b_lon = horizon * dt
    lqr_inverse = -1 / (b_lon * LQR_Q_LONGITUDINAL * b_lon + LQR_R_LONGITUDINAL)
    lqr_gain = lqr_inverse * b_lon * LQR_Q_LONGITUDINAL
    gains = np.array([-STOPPING_PROPORTIONAL_GAIN, lqr_gain])  # indexed by "not stopping"
    # B₂ before step k (k·dt summed step by step) and after the horizon.
    b2_running = np.cumsum(np.full(horizon, dt))
    b2_before = np.concatenate([[0.0], b2_running[:-1]])
    return gains, b2_before, b2_running[-1]


def simulate_proposals(
    proposal_states: np.ndarray,
    initial_state: np.ndarray,
    profiles: Callable[[np.ndarray, float], tuple[np.ndarray, np.ndarray]] | None = None,
) -> np.ndarray:
    """NAVSIM ``PDMSimulator.simulate_proposals`` (navsim.md §3.3).

    Tracks the reference poses with the batch LQR tracker and propagates the kinematic bicycle model for
    ``T − 1`` steps of 0.1 s (T = 41). Vectorised over P; the arithmetic follows the official code step by
    step (the 10-step lateral composition A ← A_k·A, B ← A_k·B + b, g ← A_k·g + g_k is written out as the
    left-to-right running sums it reduces to, which is exact because the skipped terms are ·0 and ·1).

    proposal_states (P, T, 11) reference states (only x, y, heading are used); initial_state (11,) the ego
    state at t₀, or (P, 11) one per proposal (the fast path batches proposals of many scenes) ->
    simulated states (P, T, 11) with state 0 = the initial state. ``profiles`` replaces the pinv
    least-squares fits (:func:`velocity_curvature_profiles`, the default) by another solver.
    """
    references = np.asarray(proposal_states, dtype=np.float64)
    initial_state = np.asarray(initial_state, dtype=np.float64)
    batch, num_states = references.shape[:2]
    dt = DT  # tracker discretisation = proposal_sampling.interval_length
    dt_s = _SAMPLING_TIME_S  # bicycle integration step = TimePoint difference in seconds
    horizon = TRACKING_HORIZON

    if batch == 0:
        return references.copy()
    velocity_profile, curvature_profile = (profiles or velocity_curvature_profiles)(
        references[..., :3], dt
    )
    reference_velocities, reference_moving, negative_curvatures = _look_ahead(
        velocity_profile, curvature_profile, num_states, horizon
    )

    reference_x = np.ascontiguousarray(references[..., X].T)  # (T, P)
    reference_y = np.ascontiguousarray(references[..., Y].T)
    reference_heading = np.ascontiguousarray(references[..., HEADING].T)
    reference_sin, reference_cos = np.sin(reference_heading), np.cos(reference_heading)

    gains, b2_before, b2_final = _tracker_gains(horizon, dt)

    accel_gain = dt_s / (dt_s + ACCEL_TIME_CONSTANT)
    steering_gain = dt_s / (dt_s + STEERING_ANGLE_TIME_CONSTANT)

    ones = np.ones((batch, horizon - 1))
    running = np.zeros((batch, horizon))  # Σ_{i<k} accel·dt, k = 0 … H−1
    terms = np.empty((batch, 4, horizon))  # rows: A_k[0,1], A_k[1,2], A_k[1,2]·B₂, g_k[1]

    initial_states = np.broadcast_to(initial_state, (batch, STATE_SIZE))
    x, y, heading, velocity, accel, steering, angular_velocity = (
        initial_states[:, column].copy()
        for column in (X, Y, HEADING, VX, AX, STEERING_ANGLE, ANGULAR_VELOCITY)
    )
    yaw_rate = velocity * np.tan(steering) / WHEEL_BASE
    columns: list[list[np.ndarray]] = [[] for _ in range(STATE_SIZE)]

    for t in range(num_states - 1):
        # --- tracker: lateral state w.r.t. reference pose t
        # −Δx·sin θ_r + Δy·cos θ_r (the same IEEE result as NAVSIM's (−Δx)·sin + Δy·cos)
        x_error, y_error = x - reference_x[t], y - reference_y[t]
        lateral_error = y_error * reference_cos[t] - x_error * reference_sin[t]
        heading_error = wrap_angle(heading - reference_heading[t])

        # --- stopping P-controller or longitudinal LQR
        reference_velocity = reference_velocities[t]
        moving = reference_moving[t] | (velocity > STOPPING_VELOCITY)
        accel_cmd = gains.take(moving.view(np.int8)) * (velocity - reference_velocity)

        # --- lateral LQR, linearised about v_k = v + Σ_{i<k} accel·dt over the horizon
        _accumulate(ones * (accel_cmd * dt)[:, None], axis=1, out=running[:, 1:])
        lateral_cmd = _lateral_command(
            velocity[:, None] + running,
            negative_curvatures[t],
            (lateral_error, heading_error, steering),
            terms,
            b2_before,
            b2_final,
        )
        steering_rate_cmd = lateral_cmd * moving  # 0 for the stopping controller

        # --- kinematic bicycle: first-order command filters
        new_accel = accel_gain * (accel_cmd - accel) + accel
        ideal_steering = dt_s * steering_rate_cmd + steering
        filtered_steering = steering_gain * (ideal_steering - steering) + steering
        steering_rate = (filtered_steering - steering) / dt_s

        # --- Euler step with the old v, θ and δ
        x = x + velocity * np.cos(heading) * dt_s
        y = y + velocity * np.sin(heading) * dt_s
        heading = principal_value(heading + yaw_rate * dt_s)
        velocity = velocity + new_accel * dt_s
        steering = np.minimum(
            np.maximum(steering + steering_rate * dt_s, -MAX_STEERING_ANGLE), MAX_STEERING_ANGLE
        )
        yaw_rate = velocity * np.tan(steering) / WHEEL_BASE  # = the new angular velocity
        angular_acceleration = (yaw_rate - angular_velocity) / dt_s
        angular_velocity, accel = yaw_rate, new_accel

        for column, value in (
            (X, x),
            (Y, y),
            (HEADING, heading),
            (VX, velocity),
            (AX, new_accel),
            (STEERING_ANGLE, steering),
            (STEERING_RATE, steering_rate),
            (ANGULAR_VELOCITY, angular_velocity),
            (ANGULAR_ACCELERATION, angular_acceleration),
        ):
            columns[column].append(value)

    simulated = np.zeros(references.shape, dtype=np.float64)
    simulated[:, 0] = initial_states
    for column, values in enumerate(columns):
        if values:  # VY and AY stay 0 after t₀ (kinematic bicycle)
            simulated[:, 1:, column] = np.stack(values, axis=1)
    return simulated
