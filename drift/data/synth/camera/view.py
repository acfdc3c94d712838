"""Camera model, frames and projection of the semantic front camera; near clipping and haze.

Frames: the ego rear-axle frame has x forward, y left, z up. The camera sits at
``CameraModel.translation`` in that frame and looks along +x without rotation, so a camera-frame
point (X forward, Y left, Z up) projects to ``u = cx − fx·Y/X`` (image right = vehicle right) and
``v = cy − fy·Z/X`` (image down = world down); the horizon is the row ``v = cy``. Everything
crossing the near plane is clipped in 3-D (Sutherland–Hodgman) before projection.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drift.data.synth.camera.style import (
    COORD_LIMIT,
    FOG_DISTANCE_M,
    FOG_POWER,
    HAZE,
    NEAR_M,
    ONE,
)


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera (intrinsics in pixels) mounted at ``translation`` in the rear-axle frame."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    translation: tuple[float, float, float]  # (x fwd, y left, z up) metres, rear-axle frame

    @classmethod
    def cam_f0(cls, width: int) -> CameraModel:
        """NAVSIM's front camera CAM_F0 scaled to ``width`` pixels (height keeps 16:9)."""
        # sumo.md: CAM_F0 (nuPlan rig, from a real nuPlan log database): 1920×1080,
        # fx = fy = 1545, cx = 960, cy = 560, translation ≈ (1.62, −0.01, 1.52) m.
        # Distortion [−0.356, 0.173, −0.002, 0, −0.052] is ignored: this is a pure pinhole model,
        # and the camera is taken as level, looking straight along the ego heading.
        s = width / 1920.0
        return cls(
            width=int(width),
            height=int(round(1080 * s)),
            fx=1545.0 * s,
            fy=1545.0 * s,
            cx=960.0 * s,
            cy=560.0 * s,
            translation=(1.62, -0.01, 1.52),
        )


# ---- frames and projection -------------------------------------------------------------------
@dataclass(frozen=True)
class View:
    camera: CameraModel
    ego_pose: np.ndarray

    def to_camera(self, xy: np.ndarray, z: np.ndarray | float = 0.0) -> np.ndarray:
        """(N, 2) global xy (+ z) → (N, 3) camera-frame (X fwd, Y left, Z up)."""
        x0, y0, h = (float(v) for v in self.ego_pose[:3])
        c, s = np.cos(h), np.sin(h)
        tx, ty, tz = self.camera.translation
        dx = xy[:, 0] - x0
        dy = xy[:, 1] - y0
        out = np.empty((len(xy), 3))
        out[:, 0] = c * dx + s * dy - tx
        out[:, 1] = -s * dx + c * dy - ty
        out[:, 2] = np.asarray(z, dtype=np.float64) - tz
        return out

    def rotate(self, heading: np.ndarray) -> np.ndarray:
        """Global headings → ego-frame headings (the camera is not rotated w.r.t. the ego)."""
        return np.asarray(heading, dtype=np.float64) - float(self.ego_pose[2])

    def project(self, pts: np.ndarray) -> np.ndarray:
        """(..., 3) camera points with X > 0 → (..., 2) pixel coordinates (float)."""
        cam = self.camera
        inv = 1.0 / np.maximum(pts[..., 0], 1e-6)
        uv = np.empty(pts.shape[:-1] + (2,))
        uv[..., 0] = cam.cx - cam.fx * pts[..., 1] * inv
        uv[..., 1] = cam.cy - cam.fy * pts[..., 2] * inv
        return np.clip(uv, -COORD_LIMIT, COORD_LIMIT)

    def outside_sides(self, pts: np.ndarray) -> np.ndarray:
        """(..., K, 3) point groups → (...,) True where all K lie outside one side plane."""
        cam = self.camera
        x, y, z = pts[..., 0], pts[..., 1], pts[..., 2]
        left = (cam.fx * y - cam.cx * x).min(axis=-1) > 0  # u < 0
        right = (-cam.fx * y - (cam.width - cam.cx) * x).min(axis=-1) > 0  # u > W
        top = (cam.fy * z - cam.cy * x).min(axis=-1) > 0  # v < 0
        bottom = (-cam.fy * z - (cam.height - cam.cy) * x).min(axis=-1) > 0  # v > H
        return left | right | top | bottom


def clip_near(poly: np.ndarray, near: float = NEAR_M, keep_below: bool = False) -> np.ndarray:
    """Sutherland–Hodgman clip of a (P, 3) camera-frame polygon against the plane X = near.

    Keeps the part with X ≥ near (or X ≤ near when ``keep_below``); returns (Q, 3), Q may be 0.
    """
    x = poly[:, 0]
    inside = x <= near if keep_below else x >= near
    if inside.all():
        return poly
    if not inside.any():
        return poly[:0]
    nxt = np.concatenate([poly[1:], poly[:1]])
    crossing = inside != np.concatenate([inside[1:], inside[:1]])
    dx = nxt[:, 0] - x
    t = np.where(crossing, (near - x) / np.where(crossing, dx, 1.0), 0.0)
    inter = poly + t[:, None] * (nxt - poly)
    inter[:, 0] = near
    stacked = np.stack([poly, inter], axis=1).reshape(-1, 3)
    return stacked[np.stack([inside, crossing], axis=1).reshape(-1)]


def fog_factor(x_forward: np.ndarray | float) -> np.ndarray:
    """Haze fraction in [0, 1) at camera depth ``x_forward`` (metres)."""
    x = np.maximum(np.asarray(x_forward, dtype=np.float64), 0.0)
    return 1.0 - np.exp(-((x / FOG_DISTANCE_M) ** FOG_POWER))


def fogged(colour: np.ndarray, x_forward: float, strength: float = 1.0) -> tuple:
    f = float(fog_factor(x_forward)) * strength
    c = np.asarray(colour, dtype=np.float64) * (1.0 - f) + HAZE * f
    return tuple(float(v) for v in np.clip(c, 0, 255))


def to_int(uv: np.ndarray) -> np.ndarray:
    return np.round(uv * ONE).astype(np.int32)
