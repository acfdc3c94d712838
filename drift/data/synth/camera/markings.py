"""Lane markings of the semantic front camera: solid borders and dashed lines between lanes."""

from __future__ import annotations

import cv2
import numpy as np

from drift.data.map import LANE, Lane, MapLayers
from drift.data.synth.camera.style import (
    DASH_M,
    DASH_PERIOD_M,
    DENSIFY_STEP_M,
    MARKING_HALF_WIDTH_M,
    MARKING_MIN_PX,
    MARKING_RANGE_M,
    MARKING_WHITE,
    NEAR_M,
    SHIFT,
)
from drift.data.synth.camera.view import View, clip_near, to_int


# ---- lane markings ---------------------------------------------------------------------------
def line_starts(lengths: np.ndarray) -> np.ndarray:
    return np.cumsum(lengths) - lengths


def _set_normals(pts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """(N, 2) left unit normals at the vertices of concatenated polylines (averaged tangents)."""
    d = np.diff(pts[:, :2], axis=0)
    d /= np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
    d[line_starts(lengths)[1:] - 1] = 0.0  # no segment joins two polylines
    tangent = np.zeros((len(pts), 2))
    tangent[:-1] += d
    tangent[1:] += d
    tangent /= np.maximum(np.hypot(tangent[:, 0], tangent[:, 1]), 1e-9)[:, None]
    return np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)


def _set_densify(pts: np.ndarray, lengths: np.ndarray, step: float) -> tuple:
    """Insert vertices so no segment of the concatenated polylines exceeds ``step``."""
    ends = np.cumsum(lengths) - 1
    seg = np.hypot(*np.diff(pts[:, :2], axis=0).T)
    k = np.ones(len(pts), dtype=np.int64)
    k[:-1] = np.maximum(np.ceil(seg / step), 1).astype(np.int64)
    k[ends] = 1
    if (k == 1).all():
        return pts, lengths
    idx = np.repeat(np.arange(len(pts)), k)
    frac = (np.arange(len(idx)) - np.repeat(np.cumsum(k) - k, k)) / np.repeat(k, k)
    nxt = np.minimum(idx + 1, len(pts) - 1)
    out = pts[idx] + frac[:, None] * (pts[nxt] - pts[idx])
    return out, np.add.reduceat(k, line_starts(lengths))


def _marking_sides(lanes: dict[str, Lane], chosen: list[Lane]) -> tuple[np.ndarray, np.ndarray]:
    """Per lane: left side dashed? (bool) and right side code (0 skip, 1 solid, 2 dashed).

    A side with a neighbour of the same roadblock is dashed and drawn once per pair (by the
    lane on the right of it); a side without a neighbour is the roadblock border, solid.
    """
    left = np.array([bool(lane.left_neighbor) for lane in chosen], dtype=bool)
    right = np.ones(len(chosen), dtype=np.int8)
    for i, lane in enumerate(chosen):
        if lane.right_neighbor:
            other = lanes.get(lane.right_neighbor)
            right[i] = 0 if other is not None and other.left_neighbor == lane.id else 2
    return left, right


def _boundary_set(lanes: dict[str, Lane], chosen: list[Lane], pts: np.ndarray) -> tuple:
    """Boundary polylines of ``chosen`` lanes whose concatenated centerlines are ``pts``.

    Returns (points (M, D), lengths (B,), dashed (B,)): the centerlines offset by ±width/2.
    """
    lengths = np.array([len(lane.centerline) for lane in chosen])
    half = np.repeat(np.array([0.5 * float(lane.width) for lane in chosen]), lengths)
    offset = _set_normals(pts, lengths) * half[:, None]
    left_pts, right_pts = pts.copy(), pts.copy()
    left_pts[:, :2] += offset
    right_pts[:, :2] -= offset
    left_dashed, right_code = _marking_sides(lanes, chosen)
    use_right = right_code > 0
    points = np.concatenate([left_pts, right_pts[np.repeat(use_right, lengths)]], axis=0)
    out_lengths = np.concatenate([lengths, lengths[use_right]])
    dashed = np.concatenate([left_dashed, right_code[use_right] == 2])
    return points, out_lengths, dashed


def marking_lanes(map_patch: MapLayers) -> list[Lane]:
    return [ln for ln in map_patch.lanes.values() if ln.layer == LANE and len(ln.centerline) >= 2]


def lane_boundaries(map_patch: MapLayers) -> list[tuple[np.ndarray, bool]]:
    """Lane markings of a map as (global (P, 2) polyline, dashed) pairs (LANE objects only).

    Dashed between two lanes of one roadblock (``left_neighbor`` / ``right_neighbor``), once per
    pair; solid at a roadblock border. Each is the lane centerline offset by ±width/2.
    """
    chosen = marking_lanes(map_patch)
    if not chosen:
        return []
    pts = np.concatenate([np.asarray(ln.centerline, dtype=np.float64)[:, :2] for ln in chosen])
    points, lengths, dashed = _boundary_set(map_patch.lanes, chosen, pts)
    lines = np.split(points, np.cumsum(lengths)[:-1])
    return list(zip(lines, dashed.tolist(), strict=True))


def _marking_half_width(x: np.ndarray, px_fx: float) -> np.ndarray:
    """Half-width (m) of a line at camera depth x: 7.5 cm, but ≥ MARKING_MIN_PX on screen."""
    return np.maximum(MARKING_HALF_WIDTH_M, 0.5 * MARKING_MIN_PX * x / px_fx)


def _dash_quads(pts: np.ndarray, lengths: np.ndarray, px_fx: float) -> np.ndarray:
    """(D, 4, 3) dash quads along concatenated camera-frame polylines, by arc length."""
    seg = np.hypot(*np.diff(pts[:, :2], axis=0).T)
    starts = line_starts(lengths)
    seg[starts[1:] - 1] = 1.0  # a gap between polylines keeps the interpolation apart
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    a0, a1 = arc[starts], arc[starts + lengths - 1]
    phase = 0.5 * (DASH_PERIOD_M - DASH_M)
    count = np.maximum(np.ceil((a1 - a0 - phase) / DASH_PERIOD_M), 0).astype(np.int64)
    if count.sum() == 0:
        return np.zeros((0, 4, 3))
    line = np.repeat(np.arange(len(lengths)), count)
    k = np.arange(len(line)) - np.repeat(np.cumsum(count) - count, count)
    s0 = a0[line] + phase + k * DASH_PERIOD_M
    s = np.stack([s0, np.minimum(s0 + DASH_M, a1[line])], axis=1)
    px = np.interp(s, arc, pts[:, 0])
    py = np.interp(s, arc, pts[:, 1])
    d = np.stack([px[:, 1] - px[:, 0], py[:, 1] - py[:, 0]], axis=1)
    d /= np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
    half = _marking_half_width(px, px_fx)  # (D, 2)
    nx, ny = -d[:, 1:] * half, d[:, :1] * half
    quads = np.empty((len(px), 4, 3))
    quads[:, :, 0] = np.concatenate([px + nx, (px - nx)[:, ::-1]], axis=1)
    quads[:, :, 1] = np.concatenate([py + ny, (py - ny)[:, ::-1]], axis=1)
    quads[:, :, 2] = pts[0, 2]
    return quads


def draw_lane_markings(img: np.ndarray, view: View, map_patch: MapLayers, px_fx: float) -> None:
    """Solid and dashed white lane lines on the ground, up to MARKING_RANGE_M ahead.

    ``px_fx`` is the focal length of the output image: lines stay ≥ MARKING_MIN_PX wide there.
    """
    chosen = marking_lanes(map_patch)
    if not chosen:
        return
    cam = view.camera
    lengths = np.array([len(ln.centerline) for ln in chosen])
    starts = line_starts(lengths)
    centre = np.concatenate([np.asarray(ln.centerline, dtype=np.float64)[:, :2] for ln in chosen])
    pts = view.to_camera(centre, 0.0)
    # cull whole lanes: behind, beyond the marking range or outside a side plane (with margin)
    margin = np.array([float(ln.width) for ln in chosen])
    x, y = pts[:, 0], pts[:, 1]
    outside = np.zeros(len(chosen), dtype=bool)
    for plane in (
        (cam.fx * y - cam.cx * x) / np.hypot(cam.fx, cam.cx),
        (-cam.fx * y - (cam.width - cam.cx) * x) / np.hypot(cam.fx, cam.width - cam.cx),
    ):
        outside |= np.minimum.reduceat(plane, starts) > margin
    keep = (
        (np.maximum.reduceat(x, starts) > NEAR_M - margin)
        & (np.minimum.reduceat(x, starts) < MARKING_RANGE_M + margin)
        & ~outside
    )
    if not keep.any():
        return
    pts = pts[np.repeat(keep, lengths)]
    chosen = [ln for ln, k in zip(chosen, keep, strict=True) if k]
    points, b_lengths, dashed = _boundary_set(map_patch.lanes, chosen, pts)
    on_dashed = np.repeat(dashed, b_lengths)
    colour = MARKING_WHITE
    if (~dashed).any():
        _draw_solid_lines(img, view, points[~on_dashed], b_lengths[~dashed], px_fx, colour)
    if dashed.any():
        quads = _dash_quads(points[on_dashed], b_lengths[dashed], px_fx)
        _draw_dashes(img, view, quads, colour)


def _draw_solid_lines(
    img: np.ndarray, view: View, pts: np.ndarray, lengths: np.ndarray, px_fx: float, colour
) -> None:
    """Solid lines as ground strips, one fill per line (coincident lines must not cancel)."""
    pts, lengths = _set_densify(pts, lengths, DENSIFY_STEP_M)
    off = np.zeros_like(pts)
    off[:, :2] = _set_normals(pts, lengths) * _marking_half_width(pts[:, 0], px_fx)[:, None]
    left, right = pts + off, pts - off
    uv_left, uv_right = to_int(view.project(left)), to_int(view.project(right))
    starts = line_starts(lengths)
    x_min = np.minimum.reduceat(np.minimum(left[:, 0], right[:, 0]), starts)
    x_max = np.maximum.reduceat(np.maximum(left[:, 0], right[:, 0]), starts)
    for i in np.flatnonzero((x_max > NEAR_M) & (x_min < MARKING_RANGE_M)):
        a, b = starts[i], starts[i] + lengths[i]
        if x_min[i] >= NEAR_M and x_max[i] <= MARKING_RANGE_M:
            ring = np.concatenate([uv_left[a:b], uv_right[a:b][::-1]], axis=0)
        else:
            strip = np.concatenate([left[a:b], right[a:b][::-1]], axis=0)
            strip = clip_near(clip_near(strip), MARKING_RANGE_M, keep_below=True)
            if len(strip) < 3:
                continue
            ring = to_int(view.project(strip))
        cv2.fillPoly(img, [ring], colour, cv2.LINE_8, SHIFT)


def _draw_dashes(img: np.ndarray, view: View, quads: np.ndarray, colour) -> None:
    """Dash quads, near-clipped; dashes never overlap, so one even-odd fill call is safe."""
    if not len(quads):
        return
    qx = quads[:, :, 0]
    quads = quads[(qx.max(axis=1) > NEAR_M) & (qx.min(axis=1) < MARKING_RANGE_M)]
    quads = quads[~view.outside_sides(quads)]
    front = quads[:, :, 0].min(axis=1) >= NEAR_M
    rings = list(to_int(view.project(quads[front])))
    for q in quads[~front]:
        clipped = clip_near(q)
        if len(clipped) >= 3:
            rings.append(to_int(view.project(clipped)))
    if rings:
        cv2.fillPoly(img, rings, colour, cv2.LINE_8, SHIFT)
