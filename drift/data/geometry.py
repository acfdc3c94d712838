"""Frame transforms shared by the sources, the scene model and the scorer (numpy only)."""

from __future__ import annotations

import numpy as np


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap to [-π, π] with atan2(sin, cos), as NAVSIM does everywhere (navsim.md conventions)."""
    return np.arctan2(np.sin(angle), np.cos(angle))


def global_to_local(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Express global poses in the frame of ``origin``.

    poses: (..., 3) or (..., 2) global (x, y[, heading]); origin: (3,) global (x, y, heading).
    navsim.md §1.3: p_rel = R(−θ₀)·(p − p₀), θ_rel = wrap(θ − θ₀).
    """
    poses = np.asarray(poses, dtype=np.float64)
    c, s = np.cos(origin[2]), np.sin(origin[2])
    dx = poses[..., 0] - origin[0]
    dy = poses[..., 1] - origin[1]
    out = np.empty_like(poses)
    out[..., 0] = c * dx + s * dy
    out[..., 1] = -s * dx + c * dy
    if poses.shape[-1] >= 3:
        out[..., 2] = wrap_angle(poses[..., 2] - origin[2])
        out[..., 3:] = poses[..., 3:]
    return out


def local_to_global(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Inverse of :func:`global_to_local`."""
    poses = np.asarray(poses, dtype=np.float64)
    c, s = np.cos(origin[2]), np.sin(origin[2])
    out = np.empty_like(poses)
    out[..., 0] = origin[0] + c * poses[..., 0] - s * poses[..., 1]
    out[..., 1] = origin[1] + s * poses[..., 0] + c * poses[..., 1]
    if poses.shape[-1] >= 3:
        out[..., 2] = wrap_angle(poses[..., 2] + origin[2])
        out[..., 3:] = poses[..., 3:]
    return out


def rotate_vectors(vectors: np.ndarray, angle: float) -> np.ndarray:
    """Rotate (..., 2) vectors counter-clockwise by ``angle``."""
    c, s = np.cos(angle), np.sin(angle)
    v = np.asarray(vectors, dtype=np.float64)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)


def polyline_headings(points: np.ndarray) -> np.ndarray:
    """Heading of each vertex toward the next; the last repeats the previous (navsim.md §2)."""
    d = np.diff(points[:, :2], axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]]) if len(h) else np.zeros(len(points))


def polyline_arc_length(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length (P,) of a (P, ≥2) polyline, starting at 0."""
    seg = np.linalg.norm(np.diff(points[:, :2], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners (N, 4, 2) of oriented boxes (N, ≥5) given as (x, y, heading, length, width, ...).

    Order: front-left, front-right, rear-right, rear-left.
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    x, y, h, half_l, half_w = (
        boxes[:, 0],
        boxes[:, 1],
        boxes[:, 2],
        boxes[:, 3] / 2,
        boxes[:, 4] / 2,
    )
    local = np.stack(
        [
            np.stack([half_l, half_w], -1),
            np.stack([half_l, -half_w], -1),
            np.stack([-half_l, -half_w], -1),
            np.stack([-half_l, half_w], -1),
        ],
        axis=1,
    )  # (N, 4, 2)
    c, s = np.cos(h)[:, None], np.sin(h)[:, None]
    gx = x[:, None] + c * local[..., 0] - s * local[..., 1]
    gy = y[:, None] + s * local[..., 0] + c * local[..., 1]
    return np.stack([gx, gy], axis=-1)
