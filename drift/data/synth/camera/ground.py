"""Ground layer of the semantic front camera: sky and haze, road and walkway polygons, crosswalks.

Lane markings are drawn on the same layer by ``camera.markings``.
"""

from __future__ import annotations

import cv2
import numpy as np

from drift.data.map import CROSSWALK, WALKWAY, MapLayers
from drift.data.synth.camera.markings import line_starts
from drift.data.synth.camera.style import (
    CROSSWALK_PATCH,
    CROSSWALK_STRIPE_M,
    CROSSWALK_STRIPE_RANGE_M,
    FAR_M,
    GROUND_COLOURS,
    HAZE,
    MARKING_WHITE,
    NEAR_M,
    ROAD_LAYERS,
    SHIFT,
    SKY_HORIZON,
    SKY_ZENITH,
    WALKWAY_GREY,
)
from drift.data.synth.camera.view import CameraModel, View, clip_near, fog_factor, to_int


# ---- background ------------------------------------------------------------------------------
def _row_layout(camera: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """Per image row: sky coverage (H,) and ground haze fraction (H,)."""
    rows = np.arange(camera.height, dtype=np.float64)
    sky_cover = np.clip(camera.cy - rows + 0.5, 0.0, 1.0)
    below = rows - camera.cy
    depth = np.where(below > 1e-3, camera.fy * camera.translation[2] / np.maximum(below, 1e-3), 1e9)
    return sky_cover, fog_factor(depth)


def _sky_rows(camera: CameraModel) -> np.ndarray:
    """(H, 3) sky colour per row: horizon haze → zenith blue with the elevation angle."""
    rows = np.arange(camera.height, dtype=np.float64)
    elevation = np.clip((camera.cy - rows) / camera.fy, 0.0, None)
    t = np.clip(elevation / 0.45, 0.0, 1.0) ** 0.7
    return SKY_HORIZON[None] * (1.0 - t[:, None]) + SKY_ZENITH[None] * t[:, None]


def compose_sky_and_haze(ground: np.ndarray, camera: CameraModel) -> np.ndarray:
    """Blend the ground layer toward the haze by row depth and put the sky above the horizon.

    Per row: out = ground · (1 − f)(1 − a) + haze · f (1 − a) + sky · a, with f the haze of the
    ground at that row's depth and a the row's sky coverage (anti-aliased horizon).
    """
    sky_cover, haze = _row_layout(camera)
    gain = ((1.0 - haze) * (1.0 - sky_cover)).astype(np.float32)
    offset = (
        HAZE[None] * (haze * (1.0 - sky_cover))[:, None] + _sky_rows(camera) * sky_cover[:, None]
    )
    offset = offset.astype(np.float32)[:, None, :] + 0.5  # (H, 1, 3); +0.5 rounds on truncation
    first = int(np.count_nonzero(sky_cover >= 1.0))  # rows that are all sky
    out = np.empty_like(ground)
    w = camera.width
    if first:  # cv2.resize is a fast row broadcast
        out[:first] = cv2.resize(
            offset[:first].astype(np.uint8), (w, first), interpolation=cv2.INTER_NEAREST
        )
    rest = camera.height - first
    if rest:
        band = cv2.resize(offset[first:], (w, rest), interpolation=cv2.INTER_NEAREST)
        band += ground[first:].astype(np.float32) * gain[first:, None, None]
        out[first:] = band.astype(np.uint8)
    return out


# ---- ground polygons ---------------------------------------------------------------------------
def draw_ground_polygons(
    img: np.ndarray, view: View, groups: list[tuple[list[np.ndarray], tuple]]
) -> None:
    """Fill global (P, 2) ground polygons, culled and near-clipped, group by group in order.

    Each group is (rings, colour) and is one fill call, so its rings must not overlap (even-odd
    filling); overlapping polygons go in separate groups.
    """
    polys = [ring for rings, _ in groups for ring in rings]
    if not polys:
        return
    group_of = np.repeat(np.arange(len(groups)), [len(rings) for rings, _ in groups])
    lengths = np.array([len(p) for p in polys])
    starts = line_starts(lengths)
    pts = view.to_camera(np.concatenate(polys, axis=0)[:, :2], 0.0)
    x = pts[:, 0]
    cam = view.camera
    x_min = np.minimum.reduceat(x, starts)
    x_max = np.maximum.reduceat(x, starts)
    outside = np.zeros(len(polys), dtype=bool)
    for plane in (
        cam.fx * pts[:, 1] - cam.cx * x,
        -cam.fx * pts[:, 1] - (cam.width - cam.cx) * x,
        -cam.fy * pts[:, 2] - (cam.height - cam.cy) * x,
    ):
        outside |= np.minimum.reduceat(plane, starts) > 0
    keep = (x_max > NEAR_M) & (x_min < FAR_M) & ~outside
    uv_all = to_int(view.project(pts))
    kept = np.flatnonzero(keep)
    batch: list[np.ndarray] = []
    for n, i in enumerate(kept):
        a, b = starts[i], starts[i] + lengths[i]
        if x_min[i] >= NEAR_M:
            batch.append(uv_all[a:b])
        else:
            clipped = clip_near(pts[a:b])
            if len(clipped) >= 3:
                batch.append(to_int(view.project(clipped)))
        if batch and (n + 1 == len(kept) or group_of[kept[n + 1]] != group_of[i]):
            cv2.fillPoly(img, batch, groups[group_of[i]][1], cv2.LINE_8, SHIFT)
            batch = []


def _crosswalk_stripes(polygon: np.ndarray) -> list[np.ndarray]:
    """Zebra stripes (global (4, 2) each) across a crosswalk, spaced along its long axis."""
    p = np.asarray(polygon, dtype=np.float64)[:, :2]
    centre = p.mean(axis=0)
    q = p - centre
    _, vecs = np.linalg.eigh(q.T @ q)
    axis = vecs[:, 1]  # long axis = walking direction
    normal = np.array([-axis[1], axis[0]])
    s, t = q @ axis, q @ normal
    s0, s1 = float(s.min()), float(s.max())
    t0, t1 = float(t.min()) + 0.1, float(t.max()) - 0.1
    period = 2.0 * CROSSWALK_STRIPE_M
    count = int((s1 - s0) // period)
    if count < 1 or t1 <= t0:
        return [p]
    a = (
        s0
        + 0.5 * ((s1 - s0) - count * period)
        + 0.5 * CROSSWALK_STRIPE_M
        + period * np.arange(count)
    )
    b = a + CROSSWALK_STRIPE_M
    along = np.stack([a, b, b, a], axis=1)[..., None]  # (count, 4, 1)
    across = np.array([t0, t0, t1, t1])[None, :, None]
    return list(centre + along * axis + across * normal)


def ground_layers(
    map_patch: MapLayers, view: View, stop_lines: list[np.ndarray]
) -> list[tuple[list[np.ndarray], tuple]]:
    """Ground polygon groups (rings, colour) in paint order: walkways, road, crosswalks, stop
    lines."""
    groups: list[tuple[list[np.ndarray], tuple]] = []
    areas = list(map_patch.areas.values())
    groups += [([a.polygon], WALKWAY_GREY) for a in areas if a.layer == WALKWAY]
    for layer in ROAD_LAYERS:
        colour = GROUND_COLOURS[layer]
        groups += [
            ([rb.polygon], colour) for rb in map_patch.roadblocks.values() if rb.layer == layer
        ]
        groups += [([a.polygon], colour) for a in areas if a.layer == layer]
    crosswalks = [a.polygon for a in areas if a.layer == CROSSWALK and len(a.polygon) >= 3]
    if crosswalks:
        centres = view.to_camera(np.array([c[:, :2].mean(axis=0) for c in crosswalks]), 0.0)
        for poly, (x, y, _) in zip(crosswalks, centres, strict=True):
            if x < -20.0 or x > FAR_M:
                continue
            if np.hypot(x, y) > CROSSWALK_STRIPE_RANGE_M:
                groups.append(([poly], CROSSWALK_PATCH))
            else:
                groups.append((_crosswalk_stripes(poly), MARKING_WHITE))
    groups += [([quad], MARKING_WHITE) for quad in stop_lines]
    return groups
