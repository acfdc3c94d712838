"""Ego footprint per simulated state (navsim.md §3.4)."""

from __future__ import annotations

import numpy as np

from drift.scoring.constants import (
    EGO_HALF_LENGTH,
    EGO_HALF_WIDTH,
    HEADING,
    REAR_AXLE_TO_CENTER,
    X,
    Y,
)


def ego_centres(states: np.ndarray) -> np.ndarray:
    """(..., 2) footprint centres: rear axle + 1.461 m along the heading."""
    h = states[..., HEADING]
    return np.stack(
        [
            states[..., X] + REAR_AXLE_TO_CENTER * np.cos(h),
            states[..., Y] + REAR_AXLE_TO_CENTER * np.sin(h),
        ],
        axis=-1,
    )


def ego_corners(states: np.ndarray) -> np.ndarray:
    """(..., 4, 2) corners in NAVSIM's order FL, RL, RR, FR (the front bumper is FL–FR)."""
    c = ego_centres(states)
    h = states[..., HEADING]
    u = np.stack([np.cos(h), np.sin(h)], axis=-1)[..., None, :]
    n = np.stack([-np.sin(h), np.cos(h)], axis=-1)[..., None, :]
    sign_u = np.array([1.0, -1.0, -1.0, 1.0])[:, None]
    sign_n = np.array([1.0, 1.0, -1.0, -1.0])[:, None]
    return c[..., None, :] + EGO_HALF_LENGTH * sign_u * u + EGO_HALF_WIDTH * sign_n * n
