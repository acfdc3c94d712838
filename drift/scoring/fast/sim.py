"""Batched trajectory simulation for the fast scorer (navsim.md §3.2–3.3).

The same arithmetic as :mod:`drift.scoring.reference.simulation`, operation for operation, but batched
over proposals that belong to *different* scenes: every proposal carries its own initial ego
state and its own start time. Elementwise numpy operations give the same IEEE result whatever
the array length, and the least-squares fits go through the same ``np.linalg.pinv`` of the same
(40, 40) matrices (one LAPACK call per matrix), so with ``solver="pinv"`` the simulated states
are bit-for-bit those of :func:`drift.scoring.reference.simulation.simulate_proposals` (checked in
tests/test_scoring_fast.py).

``solver="solve"`` replaces the pinv solutions of the two regularised normal equations by a
batched LU solve of the same systems (``np.linalg.solve``; the matrices are symmetric positive
definite): the 40×40 SVDs are ~80 % of the simulation's time, the simulated states then differ
from the reference by ~1e-12 m, which the tests show leaves every sub-metric unchanged.
"""

from __future__ import annotations

import numpy as np

from drift.data.geometry import principal_value
from drift.scoring.constants import (
    DT,
    HEADING,
    NUM_PROPOSAL_STATES,
    STATE_SIZE,
    X,
    Y,
)
from drift.scoring.reference.simulation import (
    LINEAR_COLUMNS,
    simulate_proposals,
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
    linear = states[..., LINEAR_COLUMNS]
    headings = np.unwrap(states[..., HEADING], axis=-1)[..., None]
    out = np.zeros((*samples.shape, STATE_SIZE), dtype=np.float64)
    linear_hi, linear_lo = linear[rows, hi], linear[rows, lo]
    out[..., LINEAR_COLUMNS] = (linear_hi - linear_lo) / span * offset + linear_lo
    heading = (headings[rows, hi] - headings[rows, lo]) / span * offset + headings[rows, lo]
    out[..., HEADING] = principal_value(heading[..., 0])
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
    # (N, 1, 3, 3) @ (N, K, 3, 3): the same 3×3 products, matrix by matrix, as one call
    absolute = matrices(np.asarray(origins, dtype=np.float64))[:, None] @ relative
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
def _lu_least_squares(a: np.ndarray, regularizer: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The same regularised normal equations as the pinv fit, by a batched LU solve (the
    matrices are symmetric positive definite): (P, n, m), (m, m), (P, n) -> (P, m)."""
    a_t = a.transpose(0, 2, 1)
    return np.linalg.solve(a_t @ a + regularizer, np.matmul(a_t, y[..., None]))[..., 0]


def _profiles_solve(poses: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``velocity_curvature_profiles`` with LU solves in place of pinv: (P, N, 3) -> 2× (P, N−1)."""
    return velocity_curvature_profiles(poses, dt, _lu_least_squares)


# ---- the simulator ------------------------------------------------------------------------------
def simulate_batch(
    proposal_states: np.ndarray, initial_states: np.ndarray, solver: str = "pinv"
) -> np.ndarray:
    """``simulation.simulate_proposals`` with one initial state per proposal (P, 11) and a choice
    of least-squares solver: proposal_states (P, T, 11) -> simulated (P, T, 11)."""
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; expected one of {SOLVERS}")
    profiles = _profiles_solve if solver == "solve" else None
    return simulate_proposals(
        proposal_states, np.asarray(initial_states, dtype=np.float64), profiles
    )
