"""Closed-form baseline plans the scorer's curation needs (no components imported here)."""

from __future__ import annotations

import numpy as np

NUM_POSES = 8  # navsim.md §1.4
INTERVAL_S = 0.5


def constant_velocity_poses(speed: float) -> np.ndarray:
    """(8, 3) float32 navsim.md §5.1 ConstantVelocityAgent: pose_k = ((k + 1)·0.5·‖v‖, 0, 0)."""
    poses = np.zeros((NUM_POSES, 3), dtype=np.float32)
    poses[:, 0] = (np.arange(NUM_POSES) + 1) * INTERVAL_S * float(speed)
    return poses
