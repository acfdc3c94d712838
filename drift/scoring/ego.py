"""Ego footprint per simulated state (navsim.md §3.4)."""

from __future__ import annotations

import numpy as np

from drift.data.geometry import box_corners
from drift.scoring.constants import (
    EGO_LENGTH,
    EGO_WIDTH,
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
    """(..., 4, 2) footprint corners in :data:`drift.data.geometry.CORNER_ORDER` (FL, RL, RR, FR:
    the front bumper is FR–FL), NAVSIM's order."""
    centres = ego_centres(states)
    shape = centres.shape[:-1] + (1,)
    boxes = np.concatenate(
        [
            centres,
            states[..., HEADING, None],
            np.full(shape, EGO_LENGTH),
            np.full(shape, EGO_WIDTH),
        ],
        axis=-1,
    )
    return box_corners(boxes)
