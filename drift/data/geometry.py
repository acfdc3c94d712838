"""Frame transforms shared by the sources, the scene model and the scorer (numpy only)."""

from __future__ import annotations

import numpy as np


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap to [-π, π] with atan2(sin, cos), as NAVSIM does everywhere (navsim.md conventions)."""
    return np.arctan2(np.sin(angle), np.cos(angle))


def principal_value(angle: np.ndarray | float) -> np.ndarray:
    """Wrap to [-π, π) as (angle + π) mod 2π − π: nuPlan's ``principal_value``, which NAVSIM's
    interpolation and kinematic bicycle use instead of :func:`wrap_angle` (navsim.md §3.2–3.3).

    The two differ in rounding and at ±π, so each call site keeps the one NAVSIM uses there;
    these are the only two angle wraps of the code base."""
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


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


def densify_polyline(points: np.ndarray, max_spacing: float) -> np.ndarray:
    """(P', D) the polyline with evenly spaced vertices inserted on every segment longer than
    ``max_spacing``; its own vertices are kept and its shape is unchanged. ``max_spacing`` 0
    returns it as it is."""
    points = np.asarray(points, dtype=np.float64)
    if max_spacing <= 0 or len(points) < 2:
        return points
    seg = np.linalg.norm(np.diff(points[:, :2], axis=0), axis=1)
    parts = np.maximum(np.ceil(seg / max_spacing).astype(np.int64), 1)
    # vertex k of segment i is points[i] + (k / parts[i]) (points[i+1] - points[i]), k < parts[i]
    start = np.repeat(np.arange(len(seg)), parts)
    frac = (np.arange(parts.sum()) - np.repeat(np.cumsum(parts) - parts, parts)) / parts[start]
    inner = points[start] + frac[:, None] * (points[start + 1] - points[start])
    return np.concatenate([inner, points[-1:]], axis=0)


# corner order of every oriented box in the code base: NAVSIM's BBCoordsIndex (nuPlan
# OrientedBox.all_corners): front-left, rear-left, rear-right, front-right
CORNER_ORDER = ("front_left", "rear_left", "rear_right", "front_right")


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners (..., 4, 2) of oriented boxes (..., ≥5) given as (x, y, heading, length, width, ...)
    with (x, y) the box centre, in :data:`CORNER_ORDER` (FL, RL, RR, FR: the front edge is FR–FL).

    corner = centre + cos θ·lon − sin θ·lat, sin θ·lon + cos θ·lat with lon = ±length / 2,
    lat = ±width / 2: the one arithmetic of the scorer's ego footprint, its observation boxes and
    PDM-Closed's forecast, so each of them keeps the bits it was checked with.
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    x, y, h = boxes[..., 0, None], boxes[..., 1, None], boxes[..., 2, None]
    lon = (boxes[..., 3] / 2)[..., None] * np.array([1.0, -1.0, -1.0, 1.0])
    lat = (boxes[..., 4] / 2)[..., None] * np.array([1.0, 1.0, -1.0, -1.0])
    c, s = np.cos(h), np.sin(h)
    return np.stack([x + c * lon - s * lat, y + s * lon + c * lat], axis=-1)
