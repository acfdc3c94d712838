"""Semantic front camera: a game-engine-like view rendered from map polygons and agent boxes.

The benchmark has no photographs, so the planner's camera input is drawn from the scene itself
(sumo.md "A camera without photographs"): sky, grass, the drivable surface (roadblocks,
intersections, carparks), walkways, crosswalks and lane markings on the ground plane z = 0, then
agents and traffic lights as shaded cuboids, far to near (painter's algorithm), with a distance
haze so that the 100 m map patch does not end in a hard edge.

The camera looks along the ego heading (frames and projection: ``camera.view``). Output is
deterministic: numpy arithmetic plus OpenCV rasterisation, no randomness.

Modules: ``camera.view`` (camera model, frames, projection, near clipping, haze), ``camera.style``
(constants), ``camera.ground`` (sky, haze, ground polygons, crosswalks), ``camera.markings``
(lane lines), ``camera.parts`` (parts and their drawing) and ``camera.objects`` (agents and
signals as parts); this module composes them.
"""

from __future__ import annotations

import cv2
import numpy as np

from drift.data.map import MapLayers
from drift.data.synth.camera.ground import (
    compose_sky_and_haze,
    draw_ground_polygons,
    ground_layers,
)
from drift.data.synth.camera.markings import draw_lane_markings, lane_boundaries
from drift.data.synth.camera.objects import build_parts, signal_layout, stop_lines
from drift.data.synth.camera.parts import draw_objects
from drift.data.synth.camera.style import ASPHALT, GRASS
from drift.data.synth.camera.view import CameraModel, View, clip_near, fog_factor

__all__ = [
    "ASPHALT",
    "CameraModel",
    "clip_near",
    "fog_factor",
    "lane_boundaries",
    "project_points",
    "render_front_camera",
]


# ---- projection ------------------------------------------------------------------------------
def project_points(
    camera: CameraModel, ego_pose: np.ndarray, points: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Project global points (N, 3) (x, y, z up) into the image.

    Returns (uv (N, 2) float pixel coordinates, depth (N,) camera-forward metres); uv is only
    meaningful where depth > 0. The same transform the renderer uses (for overlays and tests).
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    view = View(camera, np.asarray(ego_pose, dtype=np.float64))
    cam_pts = view.to_camera(pts[:, :2], pts[:, 2])
    return view.project(cam_pts), cam_pts[:, 0]


# ---- supersampled ground layer ---------------------------------------------------------------
def _supersampling(width: int) -> int:
    """Ground-layer supersampling factor: finer for small images, where a pixel is coarse."""
    return 4 if width <= 256 else 3 if width <= 400 else 2


def _scaled(camera: CameraModel, ss: int) -> CameraModel:
    """The camera at ss× resolution; pixel centres map as x_fine = (x + 0.5)·ss − 0.5."""
    return CameraModel(
        camera.width * ss,
        camera.height * ss,
        camera.fx * ss,
        camera.fy * ss,
        (camera.cx + 0.5) * ss - 0.5,
        (camera.cy + 0.5) * ss - 0.5,
        camera.translation,
    )


# ---- entry point -----------------------------------------------------------------------------
def render_front_camera(
    camera: CameraModel,
    ego_pose: np.ndarray,
    map_patch: MapLayers,
    agent_boxes: np.ndarray,
    agent_types: np.ndarray,
    agent_ids: np.ndarray,
    signals: np.ndarray,
) -> np.ndarray:
    """Render the semantic front-camera image of one frame.

    camera: intrinsics and mounting; ego_pose: (3,) global rear-axle (x, y, heading), heading
    CCW from +x; map_patch: lanes, roadblocks and areas around the ego (global xy);
    agent_boxes: (n, 6) global box centre x, y, heading, length, width, height;
    agent_types: (n,) index into AGENT_TYPES; agent_ids: (n,) stable track ids (vehicle colour);
    signals: (L, 3) global x, y of a signal head (stop line at the end of an incoming lane) and
    its TL_GREEN / TL_YELLOW / TL_RED state.
    Returns (camera.height, camera.width, 3) uint8 RGB; identical inputs give identical bytes.
    """
    pose = np.asarray(ego_pose, dtype=np.float64)
    view = View(camera, pose)
    # the flat ground layer is rasterised without anti-aliasing at ss× resolution and averaged
    # down: exact coverage for thin, far lines and no seams between adjacent road polygons
    ss = _supersampling(camera.width)
    fine = View(_scaled(camera, ss), pose)
    ground = np.empty((camera.height * ss, camera.width * ss, 3), dtype=np.uint8)
    cv2.rectangle(ground, (0, 0), (ground.shape[1], ground.shape[0]), GRASS, -1)
    placed = signal_layout(map_patch, signals)
    groups = ground_layers(map_patch, fine, stop_lines(placed))
    draw_ground_polygons(ground, fine, groups)
    draw_lane_markings(ground, fine, map_patch, camera.fx)
    if ss > 1:
        ground = cv2.resize(ground, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    img = compose_sky_and_haze(ground, camera)
    parts, depths = build_parts(view, agent_boxes, agent_types, agent_ids, placed)
    draw_objects(img, view, parts, depths)
    return img
