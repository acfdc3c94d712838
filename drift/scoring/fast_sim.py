"""Batched trajectory simulation for the fast scorer (navsim.md §3.2–3.3).

The same arithmetic as :mod:`drift.scoring.simulation`, operation for operation, but batched
over proposals that belong to *different* scenes: every proposal carries its own initial ego
state and its own start time. Elementwise numpy operations give the same IEEE result whatever
the array length, and the least-squares fits go through the same ``np.linalg.pinv`` of the same
(40, 40) matrices (one LAPACK call per matrix), so with ``solver="pinv"`` the simulated states
are bit-for-bit those of :func:`drift.scoring.simulation.simulate_proposals` (checked in
tests/test_scoring_fast.py).

``solver="solve"`` replaces the pinv solutions of the two regularised normal equations by a
batched LU solve of the same systems (``np.linalg.solve``; the matrices are symmetric positive
definite): the 40×40 SVDs are ~80 % of the simulation's time, the simulated states then differ
from the reference by ~1e-12 m, which the tests show leaves every sub-metric unchanged.
"""

from __future__ import annotations

import numpy as np

from drift.scoring.constants import ANGULAR_ACCELERATION as ANGULAR_ACCEL
from drift.scoring.constants import (
    ANGULAR_VELOCITY,
    AX,
    DT,
    HEADING,
    NUM_PROPOSAL_STATES,
    STATE_SIZE,
    STEERING_ANGLE,
    STEERING_RATE,
    VX,
    WHEEL_BASE,
    X,
    Y,
)
from drift.scoring.simulation import (
    _LINEAR_COLUMNS,
    _SAMPLING_TIME_S,
    ACCEL_TIME_CONSTANT,
    LQR_Q_LATERAL,
    LQR_Q_LONGITUDINAL,
    LQR_R_LATERAL,
    LQR_R_LONGITUDINAL,
    MAX_STEERING_ANGLE,
    STEERING_ANGLE_TIME_CONSTANT,
    STOPPING_PROPORTIONAL_GAIN,
    STOPPING_VELOCITY,
    TRACKING_HORIZON,
    _accumulate,
    _curvature_regularizer,
    _normalize_angle,
    _principal_value,
    _profile,
    _velocity_regularizer,
    velocity_curvature_profiles,
)

SOLVERS = ("pinv", "solve")


# ---- simulator inputs (navsim.md §3.2), batched over scenes -------------------------------------
def sample_times_us(
    initial_times_us: np.ndarray, num_states: int = NUM_PROPOSAL_STATES
) -> np.ndarray:
    """(N,) int start times -> (N, num_states) int64 sample times, as ``proposal_sample_times_us``."""
    horizon = (num_states - 1) * DT
    base = np.arange(0.0, horizon + DT, DT)
    times_s = base[None] + np.asarray(initial_times_us, dtype=np.int64)[:, None] * 1e-6
    return (times_s * 1e6).astype(np.int64)[:, :num_states]


def interpolate_batch(
    times_us: np.ndarray, states: np.ndarray, samples_us: np.ndarray
) -> np.ndarray:
    """Row-wise ``simulation.interpolate_states``: (N, M) int64, (N, M, 11), (N, S) -> (N, S, 11)."""
    times = np.asarray(times_us, dtype=np.int64)
    samples = np.clip(samples_us, times[:, :1], times[:, -1:])
    hi = (times[:, None, :] < samples[:, :, None]).sum(axis=-1)  # searchsorted(side="left")
    hi = np.clip(hi, 1, times.shape[1] - 1)
    lo = hi - 1
    rows = np.arange(len(times))[:, None]
    span = (times[rows, hi] - times[rows, lo]).astype(np.float64)[..., None]
    offset = (samples - times[rows, lo]).astype(np.float64)[..., None]
    linear = states[..., _LINEAR_COLUMNS]
    headings = np.unwrap(states[..., HEADING], axis=-1)[..., None]
    out = np.zeros((*samples.shape, STATE_SIZE), dtype=np.float64)
    linear_hi, linear_lo = linear[rows, hi], linear[rows, lo]
    out[..., _LINEAR_COLUMNS] = (linear_hi - linear_lo) / span * offset + linear_lo
    heading = (headings[rows, hi] - headings[rows, lo]) / span * offset + headings[rows, lo]
    out[..., HEADING] = _principal_value(heading[..., 0])
    return out


def local_to_global_batch(poses_local: np.ndarray, origins: np.ndarray) -> np.ndarray:
    """Row-wise ``local_to_global_poses``: (N, K, 3) local poses, (N, 3) origins -> (N, K, 3)."""

    def matrices(poses: np.ndarray) -> np.ndarray:
        cos, sin = np.cos(poses[..., 2]), np.sin(poses[..., 2])
        m = np.zeros((*poses.shape[:-1], 3, 3), dtype=np.float64)
        m[..., 0, 0], m[..., 0, 1], m[..., 0, 2] = cos, -sin, poses[..., 0]
        m[..., 1, 0], m[..., 1, 1], m[..., 1, 2] = sin, cos, poses[..., 1]
        m[..., 2, 2] = 1.0
        return m

    relative = matrices(np.asarray(poses_local, dtype=np.float64))
    absolute = np.stack([matrices(o[None])[0] @ r for o, r in zip(origins, relative, strict=True)])
    return np.stack(
        [
            absolute[..., 0, 2],
            absolute[..., 1, 2],
            np.arctan2(absolute[..., 1, 0], absolute[..., 0, 0]),
        ],
        axis=-1,
    )


def agent_inputs(
    initial_states: np.ndarray,
    initial_times_us: np.ndarray,
    poses_global: np.ndarray,
    interval_s: float,
) -> np.ndarray:
    """Row-wise ``agent_proposal_states``: (N, 11), (N,), (N, K, 3) global poses -> (N, 41, 11)."""
    n, num_poses = poses_global.shape[:2]
    t0 = np.asarray(initial_times_us, dtype=np.int64)
    steps = np.arange(0.0, num_poses * interval_s, interval_s) + interval_s
    pose_times = ((steps[None] + t0[:, None] * 1e-6) * 1e6).astype(np.int64)[:, :num_poses]
    knots = np.zeros((n, num_poses + 1, STATE_SIZE), dtype=np.float64)
    knots[:, 0] = initial_states
    knots[:, 1:, X] = poses_global[..., 0]
    knots[:, 1:, Y] = poses_global[..., 1]
    knots[:, 1:, HEADING] = poses_global[..., 2]
    times = np.concatenate([t0[:, None], pose_times], axis=1)
    return interpolate_batch(times, knots, sample_times_us(t0))


# ---- least-squares fits -------------------------------------------------------------------------
def _solve(matrix: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Batched solve (P, n, n), (P, n) -> (P, n) (LAPACK gesv per matrix)."""
    return np.linalg.solve(matrix, rhs[..., None])[..., 0]


def _profiles_solve(poses: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``velocity_curvature_profiles`` with SPD solves in place of pinv: (P, N, 3) -> 2× (P, N−1)."""
    differences = np.diff(poses, axis=1)
    xy = differences[..., :2]
    heading_displacements = _normalize_angle(differences[..., 2])
    headings = poses[:, :-1, 2]
    batch, num = headings.shape
    y = xy.reshape(batch, -1)
    column = np.empty((batch, 2 * num), dtype=np.float64)
    column[:, 0::2] = np.cos(headings)
    column[:, 1::2] = np.sin(headings)
    a = np.repeat(column[..., None] * dt**2, num, axis=2)
    a[..., 0] = column * dt
    a[:, np.repeat(np.triu(np.ones((num, num), dtype=bool), k=1), 2, axis=0)] = 0.0
    a_t = a.transpose(0, 2, 1)
    x = _solve(a_t @ a + _velocity_regularizer(num), np.matmul(a_t, y[..., None])[..., 0])
    velocity = _profile(x[:, 0], x[:, 1:], dt)

    a = np.repeat(np.tri(num, dtype=np.float64)[None], batch, axis=0)
    a[:, :, 0] = velocity * dt
    a[:, 1:, 1:] *= (velocity * dt**2)[:, 1:, None]
    a_t = a.transpose(0, 2, 1)
    x = _solve(
        a_t @ a + _curvature_regularizer(num),
        np.matmul(a_t, heading_displacements[..., None])[..., 0],
    )
    return velocity, _profile(x[:, 0], x[:, 1:], dt)


# ---- the simulator ------------------------------------------------------------------------------
def simulate_batch(
    proposal_states: np.ndarray, initial_states: np.ndarray, solver: str = "pinv"
) -> np.ndarray:
    """``simulation.simulate_proposals`` with one initial state per proposal.

    proposal_states (P, T, 11) reference states (x, y, heading used), initial_states (P, 11)
    -> simulated (P, T, 11), state 0 = the proposal's initial state.
    """
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; expected one of {SOLVERS}")
    references = np.asarray(proposal_states, dtype=np.float64)
    initial_states = np.asarray(initial_states, dtype=np.float64)
    batch, num_states = references.shape[:2]
    dt = DT
    dt_s = _SAMPLING_TIME_S
    horizon = TRACKING_HORIZON
    if batch == 0:
        return references.copy()

    if solver == "pinv":
        velocity_profile, curvature_profile = velocity_curvature_profiles(references[..., :3], dt)
    else:
        velocity_profile, curvature_profile = _profiles_solve(references[..., :3], dt)
    num_profile = velocity_profile.shape[1]

    steps = np.arange(num_states - 1)
    reference_idx = np.minimum(steps + horizon, num_profile - 1)
    curvature_idx = np.minimum(steps[:, None] + np.arange(horizon)[None], reference_idx[:, None])
    reference_velocities = np.ascontiguousarray(velocity_profile[:, reference_idx].T)
    reference_moving = ~(reference_velocities <= STOPPING_VELOCITY)
    negative_curvatures = -curvature_profile[:, curvature_idx].transpose(1, 0, 2)

    reference_x = np.ascontiguousarray(references[..., X].T)
    reference_y = np.ascontiguousarray(references[..., Y].T)
    reference_heading = np.ascontiguousarray(references[..., HEADING].T)
    reference_sin, reference_cos = np.sin(reference_heading), np.cos(reference_heading)

    b_lon = horizon * dt
    lqr_inverse = -1 / (b_lon * LQR_Q_LONGITUDINAL * b_lon + LQR_R_LONGITUDINAL)
    lqr_gain = lqr_inverse * b_lon * LQR_Q_LONGITUDINAL
    gains = np.array([-STOPPING_PROPORTIONAL_GAIN, lqr_gain])
    q_lateral_error, q_heading_error, q_steering = LQR_Q_LATERAL
    b2_running = np.cumsum(np.full(horizon, dt))
    b2_before = np.concatenate([[0.0], b2_running[:-1]])
    b2_final = b2_running[-1]

    accel_gain = dt_s / (dt_s + ACCEL_TIME_CONSTANT)
    steering_gain = dt_s / (dt_s + STEERING_ANGLE_TIME_CONSTANT)

    ones = np.ones((batch, horizon - 1))
    running = np.zeros((batch, horizon))
    terms = np.empty((batch, 4, horizon))

    x, y, heading, velocity, accel, steering, angular_velocity = (
        initial_states[:, column].copy()
        for column in (X, Y, HEADING, VX, AX, STEERING_ANGLE, ANGULAR_VELOCITY)
    )
    yaw_rate = velocity * np.tan(steering) / WHEEL_BASE
    simulated = np.zeros(references.shape, dtype=np.float64)
    simulated[:, 0] = initial_states

    for t in range(num_states - 1):
        x_error, y_error = x - reference_x[t], y - reference_y[t]
        lateral_error = y_error * reference_cos[t] - x_error * reference_sin[t]
        heading_error = _normalize_angle(heading - reference_heading[t])

        reference_velocity = reference_velocities[t]
        moving = reference_moving[t] | (velocity > STOPPING_VELOCITY)
        accel_cmd = gains.take(moving.view(np.int8)) * (velocity - reference_velocity)

        _accumulate(ones * (accel_cmd * dt)[:, None], axis=1, out=running[:, 1:])
        velocities = velocity[:, None] + running
        np.multiply(velocities, dt, out=terms[:, 0])
        np.divide(terms[:, 0], WHEEL_BASE, out=terms[:, 1])
        np.multiply(terms[:, 1], b2_before, out=terms[:, 2])
        np.multiply(np.multiply(velocities, negative_curvatures[t]), dt, out=terms[:, 3])
        sums = _accumulate(terms, axis=2)
        nested = _accumulate(terms[:, 0:1, 1:] * sums[:, 1:, :-1], axis=2)[:, :, -1]
        a01, a12, b1, g1 = sums[:, :, -1].T
        a02, b0, g0 = nested.T

        error_0 = lateral_error + a01 * heading_error + a02 * steering + g0
        error_1 = _normalize_angle(heading_error + a12 * steering + g1)
        bq_0, bq_1 = b0 * q_lateral_error, b1 * q_heading_error
        denominator = bq_0 * b0 + bq_1 * b1
        tail = bq_0 * error_0 + bq_1 * error_1
        if q_steering:
            bq_2 = b2_final * q_steering
            denominator = denominator + bq_2 * b2_final
            tail = tail + bq_2 * _normalize_angle(steering)
        lateral_cmd = (-1 / (denominator + LQR_R_LATERAL)) * tail
        steering_rate_cmd = lateral_cmd * moving

        new_accel = accel_gain * (accel_cmd - accel) + accel
        ideal_steering = dt_s * steering_rate_cmd + steering
        filtered_steering = steering_gain * (ideal_steering - steering) + steering
        steering_rate = (filtered_steering - steering) / dt_s

        x = x + velocity * np.cos(heading) * dt_s
        y = y + velocity * np.sin(heading) * dt_s
        heading = _principal_value(heading + yaw_rate * dt_s)
        velocity = velocity + new_accel * dt_s
        steering = np.minimum(
            np.maximum(steering + steering_rate * dt_s, -MAX_STEERING_ANGLE), MAX_STEERING_ANGLE
        )
        yaw_rate = velocity * np.tan(steering) / WHEEL_BASE
        angular_acceleration = (yaw_rate - angular_velocity) / dt_s
        angular_velocity, accel = yaw_rate, new_accel

        row = simulated[:, t + 1]
        row[:, X], row[:, Y], row[:, HEADING], row[:, VX] = x, y, heading, velocity
        row[:, AX], row[:, STEERING_ANGLE], row[:, STEERING_RATE] = (
            new_accel,
            steering,
            steering_rate,
        )
        row[:, ANGULAR_VELOCITY], row[:, ANGULAR_ACCEL] = angular_velocity, angular_acceleration
    return simulated
