"""Semantic front camera: a game-engine-like view rendered from map polygons and agent boxes.

The benchmark has no photographs, so the planner's camera input is drawn from the scene itself
(sumo.md "A camera without photographs"): sky, grass, the drivable surface (roadblocks,
intersections, carparks), walkways, crosswalks and lane markings on the ground plane z = 0, then
agents and traffic lights as shaded cuboids, far to near (painter's algorithm), with a distance
haze so that the 100 m map patch does not end in a hard edge.

Frames: the ego rear-axle frame has x forward, y left, z up. The camera sits at
``CameraModel.translation`` in that frame and looks along +x without rotation, so a camera-frame
point (X forward, Y left, Z up) projects to ``u = cx − fx·Y/X`` (image right = vehicle right) and
``v = cy − fy·Z/X`` (image down = world down); the horizon is the row ``v = cy``. Everything
crossing the near plane is clipped in 3-D (Sutherland–Hodgman) before projection. Output is
deterministic: numpy arithmetic plus OpenCV rasterisation, no randomness.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from drift.data.map import (
    CARPARK_AREA,
    CROSSWALK,
    INTERSECTION,
    LANE,
    ROADBLOCK,
    ROADBLOCK_CONNECTOR,
    WALKWAY,
    Lane,
    MapLayers,
)
from drift.data.scene import AGENT_TYPES, TL_GREEN, TL_RED, TL_YELLOW

NEAR_M = 0.5  # near plane (camera x), clipped before projecting
FAR_M = 120.0  # ground polygons and objects entirely beyond this camera x are skipped
MARKING_RANGE_M = 80.0  # lane markings are drawn (clipped) up to this camera x
MARKING_HALF_WIDTH_M = 0.075  # 15 cm lines
MARKING_MIN_PX = 1.0  # markings never get thinner than this on screen (no aliasing shimmer)
DASH_M, DASH_PERIOD_M = 3.0, 9.0  # urban broken line: 3 m dash, 6 m gap
CROSSWALK_STRIPE_M = 0.5  # zebra: 0.5 m stripe, 0.5 m gap
CROSSWALK_STRIPE_RANGE_M = 50.0  # beyond this a crosswalk is a flat light patch
DENSIFY_STEP_M = 8.0  # longest polyline segment used for markings (perspective width interp)
FOG_DISTANCE_M = 110.0  # haze: f(x) = 1 − exp(−(x / FOG_DISTANCE_M)^FOG_POWER)
FOG_POWER = 1.6
SHIFT = 4  # sub-pixel bits for OpenCV drawing
_ONE = 1 << SHIFT
_COORD_LIMIT = float(1 << 26)  # keeps shifted int32 coordinates far from overflow

# ---- palette (RGB) -------------------------------------------------------------------------
SKY_ZENITH = np.array([84.0, 138.0, 206.0])
SKY_HORIZON = np.array([198.0, 214.0, 232.0])
HAZE = np.array([190.0, 200.0, 208.0])
GRASS = (92.0, 116.0, 74.0)
ASPHALT = (80.0, 82.0, 86.0)
CARPARK = (92.0, 92.0, 95.0)
WALKWAY_GREY = (150.0, 148.0, 142.0)
MARKING_WHITE = (226.0, 226.0, 222.0)
CROSSWALK_PATCH = (150.0, 151.0, 152.0)
GROUND_COLOURS = {
    WALKWAY: WALKWAY_GREY,
    ROADBLOCK: ASPHALT,
    ROADBLOCK_CONNECTOR: ASPHALT,
    INTERSECTION: ASPHALT,
    CARPARK_AREA: CARPARK,
}
# Road surface: the DAC drivable layers, plus roadblock connectors, which fill the junctions
# that have no INTERSECTION polygon (trivial SUMO junctions) so the road has no grass gaps.
ROAD_LAYERS = (ROADBLOCK_CONNECTOR, ROADBLOCK, INTERSECTION, CARPARK_AREA)

CAR_PALETTE = np.array(
    [
        [222, 222, 218],  # white
        [226, 226, 224],  # white
        [172, 175, 180],  # silver
        [168, 170, 172],  # silver
        [104, 106, 112],  # grey
        [36, 36, 40],  # black
        [42, 42, 46],  # black
        [34, 52, 104],  # dark blue
        [48, 96, 172],  # blue
        [168, 30, 30],  # red
        [112, 24, 30],  # dark red
        [40, 78, 56],  # dark green
        [186, 170, 134],  # beige
        [210, 170, 40],  # yellow
    ],
    dtype=np.float64,
)
GLASS = (46.0, 56.0, 68.0)
TYRE = (28.0, 28.0, 30.0)
SHIRTS = np.array(
    [[180, 40, 40], [40, 80, 160], [230, 230, 225], [40, 40, 44], [70, 130, 70], [210, 170, 50]],
    dtype=np.float64,
)
TROUSERS = np.array([[36, 40, 64], [30, 30, 32], [90, 90, 96], [140, 120, 90]], dtype=np.float64)
SKIN = np.array([[230, 190, 160], [200, 150, 110], [140, 95, 65]], dtype=np.float64)
CONE_ORANGE = (236, 110, 24)
BARRIER_ORANGE = (222, 120, 40)
OBJECT_GREY = (128, 128, 124)
POLE_GREY = (70, 72, 76)
SIGNAL_HOUSING = (30, 32, 34)
LAMP_ON = {TL_RED: (255, 36, 28), TL_YELLOW: (255, 190, 20), TL_GREEN: (40, 235, 110)}
LAMP_OFF = (52, 52, 50)
TAIL_LIGHT = (200, 24, 24)
HEAD_LIGHT = (236, 232, 200)
STRIPE_WHITE = (232, 232, 228)
# height of the three lamps (red top, yellow, green bottom) on a 3.1 … 4.1 m signal head
LAMP_Z = {TL_RED: 3.85, TL_YELLOW: 3.6, TL_GREEN: 3.35}
SIGNAL_HEAD_Z = (3.1, 4.1)
SIGNAL_ARM_Z = (4.25, 4.37)
LAMP_RADIUS_M = 0.11

# light, unit vector toward it, fixed in the ego frame (from behind-left, high): a stable look
LIGHT_DIR = np.array([-0.35, 0.45, 0.82]) / np.linalg.norm([-0.35, 0.45, 0.82])
AMBIENT, DIFFUSE = 0.5, 0.5

_TYPE_INDEX = {name: i for i, name in enumerate(AGENT_TYPES)}
_VEHICLE = _TYPE_INDEX["vehicle"]
_PEDESTRIAN = _TYPE_INDEX["pedestrian"]
_BICYCLE = _TYPE_INDEX["bicycle"]
_CONE = _TYPE_INDEX["traffic_cone"]
_BARRIER = _TYPE_INDEX["barrier"]
_CZONE = _TYPE_INDEX["czone_sign"]

# faces of an 8-corner part: bottom corners 0-3 (FL, FR, RR, RL), top corners 4-7 (same order)
_FACES = np.array(
    [[4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7], [0, 3, 2, 1]],
    dtype=np.intp,
)
_TOP_FACE = 0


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
class _View:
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
        return np.clip(uv, -_COORD_LIMIT, _COORD_LIMIT)

    def outside_sides(self, pts: np.ndarray) -> np.ndarray:
        """(..., K, 3) point groups → (...,) True where all K lie outside one side plane."""
        cam = self.camera
        x, y, z = pts[..., 0], pts[..., 1], pts[..., 2]
        left = (cam.fx * y - cam.cx * x).min(axis=-1) > 0  # u < 0
        right = (-cam.fx * y - (cam.width - cam.cx) * x).min(axis=-1) > 0  # u > W
        top = (cam.fy * z - cam.cy * x).min(axis=-1) > 0  # v < 0
        bottom = (-cam.fy * z - (cam.height - cam.cy) * x).min(axis=-1) > 0  # v > H
        return left | right | top | bottom


def project_points(
    camera: CameraModel, ego_pose: np.ndarray, points: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Project global points (N, 3) (x, y, z up) into the image.

    Returns (uv (N, 2) float pixel coordinates, depth (N,) camera-forward metres); uv is only
    meaningful where depth > 0. The same transform the renderer uses (for overlays and tests).
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    view = _View(camera, np.asarray(ego_pose, dtype=np.float64))
    cam_pts = view.to_camera(pts[:, :2], pts[:, 2])
    return view.project(cam_pts), cam_pts[:, 0]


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


def _fogged(colour: np.ndarray, x_forward: float, strength: float = 1.0) -> tuple:
    f = float(fog_factor(x_forward)) * strength
    c = np.asarray(colour, dtype=np.float64) * (1.0 - f) + HAZE * f
    return tuple(float(v) for v in np.clip(c, 0, 255))


def _to_int(uv: np.ndarray) -> np.ndarray:
    return np.round(uv * _ONE).astype(np.int32)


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


def _compose_sky_and_haze(ground: np.ndarray, camera: CameraModel) -> np.ndarray:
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
def _draw_ground_polygons(
    img: np.ndarray, view: _View, groups: list[tuple[list[np.ndarray], tuple]]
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
    starts = _line_starts(lengths)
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
    uv_all = _to_int(view.project(pts))
    kept = np.flatnonzero(keep)
    batch: list[np.ndarray] = []
    for n, i in enumerate(kept):
        a, b = starts[i], starts[i] + lengths[i]
        if x_min[i] >= NEAR_M:
            batch.append(uv_all[a:b])
        else:
            clipped = clip_near(pts[a:b])
            if len(clipped) >= 3:
                batch.append(_to_int(view.project(clipped)))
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


def _ground_layers(
    map_patch: MapLayers, view: _View, stop_lines: list[np.ndarray]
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


# ---- lane markings ---------------------------------------------------------------------------
def _line_starts(lengths: np.ndarray) -> np.ndarray:
    return np.cumsum(lengths) - lengths


def _set_normals(pts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """(N, 2) left unit normals at the vertices of concatenated polylines (averaged tangents)."""
    d = np.diff(pts[:, :2], axis=0)
    d /= np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
    d[_line_starts(lengths)[1:] - 1] = 0.0  # no segment joins two polylines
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
    return out, np.add.reduceat(k, _line_starts(lengths))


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


def _marking_lanes(map_patch: MapLayers) -> list[Lane]:
    return [ln for ln in map_patch.lanes.values() if ln.layer == LANE and len(ln.centerline) >= 2]


def lane_boundaries(map_patch: MapLayers) -> list[tuple[np.ndarray, bool]]:
    """Lane markings of a map as (global (P, 2) polyline, dashed) pairs (LANE objects only).

    Dashed between two lanes of one roadblock (``left_neighbor`` / ``right_neighbor``), once per
    pair; solid at a roadblock border. Each is the lane centerline offset by ±width/2.
    """
    chosen = _marking_lanes(map_patch)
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
    starts = _line_starts(lengths)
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


def _draw_lane_markings(img: np.ndarray, view: _View, map_patch: MapLayers, px_fx: float) -> None:
    """Solid and dashed white lane lines on the ground, up to MARKING_RANGE_M ahead.

    ``px_fx`` is the focal length of the output image: lines stay ≥ MARKING_MIN_PX wide there.
    """
    chosen = _marking_lanes(map_patch)
    if not chosen:
        return
    cam = view.camera
    lengths = np.array([len(ln.centerline) for ln in chosen])
    starts = _line_starts(lengths)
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
    img: np.ndarray, view: _View, pts: np.ndarray, lengths: np.ndarray, px_fx: float, colour
) -> None:
    """Solid lines as ground strips, one fill per line (coincident lines must not cancel)."""
    pts, lengths = _set_densify(pts, lengths, DENSIFY_STEP_M)
    off = np.zeros_like(pts)
    off[:, :2] = _set_normals(pts, lengths) * _marking_half_width(pts[:, 0], px_fx)[:, None]
    left, right = pts + off, pts - off
    uv_left, uv_right = _to_int(view.project(left)), _to_int(view.project(right))
    starts = _line_starts(lengths)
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
            ring = _to_int(view.project(strip))
        cv2.fillPoly(img, [ring], colour, cv2.LINE_8, SHIFT)


def _draw_dashes(img: np.ndarray, view: _View, quads: np.ndarray, colour) -> None:
    """Dash quads, near-clipped; dashes never overlap, so one even-odd fill call is safe."""
    if not len(quads):
        return
    qx = quads[:, :, 0]
    quads = quads[(qx.max(axis=1) > NEAR_M) & (qx.min(axis=1) < MARKING_RANGE_M)]
    quads = quads[~view.outside_sides(quads)]
    front = quads[:, :, 0].min(axis=1) >= NEAR_M
    rings = list(_to_int(view.project(quads[front])))
    for q in quads[~front]:
        clipped = clip_near(q)
        if len(clipped) >= 3:
            rings.append(_to_int(view.project(clipped)))
    if rings:
        cv2.fillPoly(img, rings, colour, cv2.LINE_8, SHIFT)


# ---- objects (agents, traffic lights) --------------------------------------------------------
@dataclass
class _Parts:
    """Hexahedral parts (a bottom and a top rectangle) grouped into objects, with decals.

    A decal is a quad on one face of a part, in the face's (a along the bottom edge, b up)
    coordinates; it is drawn right after its part when that face is visible (windows, lights).
    """

    rows: list[list[float]]  # obj, x, y, heading, hl0, hw0, hl1, hw1, dx1, z0, z1 (global)
    side: list[tuple]  # side colour per part
    top: list[tuple]  # top colour per part
    decals: list[list[float]]  # part, face, a0, a1, b0, b1, r, g, b, emissive
    lamps: list[tuple[int, np.ndarray, float, int]]  # (obj, head front centre xy, facing, state)

    def add(self, obj: int, x, y, h, hl0, hw0, z0, z1, side, top=None, hl1=None, hw1=None, dx1=0.0):
        """Append a part; returns its index."""
        hl1 = hl0 if hl1 is None else hl1
        hw1 = hw0 if hw1 is None else hw1
        self.rows.append([obj, x, y, h, hl0, hw0, hl1, hw1, dx1, z0, z1])
        self.side.append(tuple(side))
        self.top.append(tuple(side if top is None else top))
        return len(self.rows) - 1

    def decal(self, part: int, face: int, a: tuple, b: tuple, colour, emissive: bool = False):
        self.decals.append([part, face, a[0], a[1], b[0], b[1], *colour, float(emissive)])


# face indices into _FACES
_FRONT, _RIGHT, _REAR, _LEFT = 1, 2, 3, 4
_SIDES = (_FRONT, _RIGHT, _REAR, _LEFT)


def _pick(palette: np.ndarray, key: int, salt: int = 0) -> tuple:
    """Deterministic palette entry from an integer id (Knuth multiplicative hash)."""
    hashed = ((int(key) + 0x9E37 * salt) * 2654435761) & 0xFFFFFFFF
    return tuple(palette[(hashed >> 11) % len(palette)])


def _lights(parts: _Parts, body: int, b: tuple, inset: float = 0.04, size: float = 0.17) -> None:
    for a in ((inset, inset + size), (1 - inset - size, 1 - inset)):
        parts.decal(body, _REAR, a, b, TAIL_LIGHT, emissive=True)
        parts.decal(body, _FRONT, a, b, HEAD_LIGHT, emissive=True)


def _vehicle_parts(parts: _Parts, obj: int, box: np.ndarray, colour: tuple) -> None:
    x, y, h, length, width, height = (float(v) for v in box[:6])
    hl, hw = 0.5 * length, 0.5 * width
    height = max(height, 0.5)
    wheels = min(0.32, 0.2 * height)
    if length > 6.5 or height > 2.6:  # truck / bus: one tall body over the wheels
        parts.add(obj, x, y, h, hl * 0.95, hw * 0.9, 0.0, wheels, TYRE)
        body = parts.add(obj, x, y, h, hl, hw, wheels, height, colour)
        parts.decal(body, _FRONT, (0.05, 0.95), (0.5, 0.92), GLASS)
        if length > 9.5:  # bus: a band of side windows
            for face in (_LEFT, _RIGHT):
                parts.decal(body, face, (0.03, 0.97), (0.5, 0.9), GLASS)
            parts.decal(body, _REAR, (0.1, 0.9), (0.6, 0.9), GLASS)
        _lights(parts, body, (0.08, 0.18), 0.03, 0.1)
        return
    belt = wheels + 0.45 * (height - wheels)
    parts.add(obj, x, y, h, hl * 0.9, hw * 0.88, 0.0, wheels, TYRE)
    body = parts.add(obj, x, y, h, hl, hw, wheels, belt, colour)
    _lights(parts, body, (0.5, 0.85))
    cabin = parts.add(
        obj, x, y, h, hl * 0.56, hw * 0.94, belt, height, colour, colour,
        hl1=hl * 0.38, hw1=hw * 0.8, dx1=-0.06 * length,
    )  # fmt: skip
    for face in _SIDES:
        parts.decal(cabin, face, (0.08, 0.92), (0.1, 0.88), GLASS)


def _person_parts(parts: _Parts, obj: int, box: np.ndarray, key: int, bicycle: bool) -> None:
    x, y, h, length, width, height = (float(v) for v in box[:6])
    height = max(height, 0.8)
    shirt, trousers, skin = _pick(SHIRTS, key), _pick(TROUSERS, key, 1), _pick(SKIN, key, 2)
    depth, breadth = min(0.5 * length, 0.15), min(0.5 * width, 0.23)
    if bicycle:  # a thin dark bike (wheels and frame) under a rider
        parts.add(obj, x, y, h, 0.48 * length, 0.03, 0.0, 0.4 * height, TYRE)
        parts.add(obj, x, y, h, depth * 0.7, breadth * 0.7, 0.38 * height, 0.55 * height, trousers)
        parts.add(obj, x, y, h, depth, breadth, 0.55 * height, 0.86 * height, shirt)
    else:
        parts.add(obj, x, y, h, depth * 0.8, breadth * 0.8, 0.0, 0.5 * height, trousers)
        parts.add(obj, x, y, h, depth, breadth, 0.5 * height, 0.86 * height, shirt)
    head = min(0.11, 0.07 * height)
    parts.add(obj, x, y, h, head, head, 0.87 * height, height, skin)


def _static_parts(parts: _Parts, obj: int, box: np.ndarray, kind: int) -> None:
    x, y, h, length, width, height = (float(v) for v in box[:6])
    hl, hw, height = 0.5 * length, 0.5 * width, max(height, 0.1)
    if kind == _CONE:
        cone = parts.add(
            obj, x, y, h, hl, hw, 0.0, height, CONE_ORANGE, hl1=0.15 * hl, hw1=0.15 * hw
        )
        for face in _SIDES:
            parts.decal(cone, face, (0.0, 1.0), (0.45, 0.65), STRIPE_WHITE)
    elif kind in (_BARRIER, _CZONE):
        barrier = parts.add(obj, x, y, h, hl, hw, 0.0, height, BARRIER_ORANGE)
        for face in _SIDES:
            parts.decal(barrier, face, (0.0, 1.0), (0.55, 0.8), STRIPE_WHITE)
    else:
        parts.add(obj, x, y, h, hl, hw, 0.0, height, OBJECT_GREY)


def _lane_ends(map_patch: MapLayers) -> tuple[list[Lane], np.ndarray]:
    """LANE objects and their centerline end points (K, 2), where signals stand."""
    lanes = _marking_lanes(map_patch)
    ends = np.array([ln.centerline[-1, :2] for ln in lanes], dtype=np.float64).reshape(-1, 2)
    return lanes, ends


def _signal_geometry(
    map_patch: MapLayers, lane_ends: tuple[list[Lane], np.ndarray], xy: np.ndarray
) -> tuple[float, float, float] | None:
    """(facing heading, pole offset to the right, lane width) from the lane ending at a signal.

    None when no LANE ends within 3 m of the signal.
    """
    lanes, ends = lane_ends
    if not lanes:
        return None
    dist = np.hypot(ends[:, 0] - xy[0], ends[:, 1] - xy[1])
    best = lanes[int(np.argmin(dist))]
    if dist.min() > 3.0:
        return None
    tail = np.asarray(best.centerline[-2:, :2], dtype=np.float64)
    heading = float(np.arctan2(tail[1, 1] - tail[0, 1], tail[1, 0] - tail[0, 0]))
    offset, lane, seen = 0.5 * best.width, best, {best.id}
    while lane.right_neighbor and lane.right_neighbor in map_patch.lanes:
        lane = map_patch.lanes[lane.right_neighbor]
        if lane.id in seen:
            break
        seen.add(lane.id)
        offset += lane.width
    return heading + np.pi, offset + 0.6, float(best.width)


def _signal_layout(
    map_patch: MapLayers, signals: np.ndarray
) -> list[tuple[np.ndarray, int, tuple[float, float, float] | None]]:
    """Per signal: (global xy, state, lane geometry or None)."""
    sig = np.asarray(signals, dtype=np.float64).reshape(-1, 3)
    if not len(sig):
        return []
    lane_ends = _lane_ends(map_patch)
    return [(s[:2].copy(), int(s[2]), _signal_geometry(map_patch, lane_ends, s[:2])) for s in sig]


def _stop_lines(signals: list) -> list[np.ndarray]:
    """A 0.4 m white bar across the lane just before each signal (global (4, 2) quads)."""
    quads = []
    for xy, _, geometry in signals:
        if geometry is None:
            continue
        facing, _, width = geometry
        along = -np.array([np.cos(facing), np.sin(facing)])  # driving direction
        across = np.array([-along[1], along[0]]) * 0.5 * width
        a, b = xy - 0.45 * along, xy - 0.05 * along
        quads.append(np.array([a - across, b - across, b + across, a + across]))
    return quads


def _signal_parts(
    parts: _Parts,
    obj: int,
    view: _View,
    xy: np.ndarray,
    state: int,
    geometry: tuple[float, float, float] | None,
) -> None:
    """Pole (at the roadside when the signal's lane is known), arm and a head over the lane."""
    if geometry is None:  # no lane found: face the camera, pole under the head
        cam_xy = np.asarray(view.ego_pose[:2], dtype=np.float64)
        facing = float(np.arctan2(cam_xy[1] - xy[1], cam_xy[0] - xy[0]))
        pole = xy
    else:
        facing, offset, _ = geometry
        # the head faces the approaching traffic, whose right is the facing direction's left
        pole = xy + offset * np.array([-np.sin(facing), np.cos(facing)])
    z0, z1 = SIGNAL_HEAD_Z
    top = SIGNAL_ARM_Z[1] if geometry is not None else z0
    parts.add(obj, pole[0], pole[1], facing, 0.09, 0.09, 0.0, top, POLE_GREY)
    span = pole - xy
    dist = float(np.hypot(*span))
    if dist > 0.3:
        mid = 0.5 * (pole + xy)
        heading = float(np.arctan2(span[1], span[0]))
        parts.add(obj, mid[0], mid[1], heading, 0.5 * dist, 0.05, *SIGNAL_ARM_Z, POLE_GREY)
    parts.add(obj, xy[0], xy[1], facing, 0.15, 0.2, z0, z1, SIGNAL_HOUSING)
    front = xy + 0.16 * np.array([np.cos(facing), np.sin(facing)])
    parts.lamps.append((obj, front, facing, state))


def _part_corners(view: _View, rows: np.ndarray) -> np.ndarray:
    """(P, 8, 3) camera-frame corners of hexahedral parts."""
    h = view.rotate(rows[:, 3])
    c, s = np.cos(h)[:, None], np.sin(h)[:, None]
    sx = np.array([1.0, 1.0, -1.0, -1.0])
    sy = np.array([1.0, -1.0, -1.0, 1.0])
    lx = np.concatenate([sx * rows[:, 4:5], rows[:, 8:9] + sx * rows[:, 6:7]], axis=1)
    ly = np.concatenate([sy * rows[:, 5:6], sy * rows[:, 7:8]], axis=1)
    centre = view.to_camera(rows[:, 1:3], 0.0)
    corners = np.empty((len(rows), 8, 3))
    corners[:, :, 0] = centre[:, :1] + c * lx - s * ly
    corners[:, :, 1] = centre[:, 1:2] + s * lx + c * ly
    corners[:, :4, 2] = rows[:, 9:10] + centre[:, 2:3]
    corners[:, 4:, 2] = rows[:, 10:11] + centre[:, 2:3]
    return corners


def _face_shading(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per part and face: visible (P, 6) bool (back-face culling) and Lambert shade (P, 6)."""
    faces = corners[:, _FACES]  # (P, 6, 4, 3)
    normal = np.cross(faces[:, :, 1] - faces[:, :, 0], faces[:, :, 3] - faces[:, :, 0])
    normal += np.cross(faces[:, :, 3] - faces[:, :, 2], faces[:, :, 1] - faces[:, :, 2])
    outward = faces.mean(axis=2) - corners.mean(axis=1)[:, None]
    normal *= np.where((normal * outward).sum(-1) < 0, -1.0, 1.0)[..., None]
    normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
    visible = (normal * -faces[:, :, 0]).sum(-1) > 1e-9
    shade = AMBIENT + DIFFUSE * np.clip(normal @ LIGHT_DIR, 0.0, None)
    return visible, shade


def _decal_corners(corners: np.ndarray, decals: np.ndarray) -> np.ndarray:
    """(D, 4, 3) camera-frame decal quads, bilinear in their face's corners."""
    face = corners[decals[:, 0].astype(int)[:, None], _FACES[decals[:, 1].astype(int)]]
    c0, c1, c2, c3 = face[:, 0], face[:, 1], face[:, 2], face[:, 3]

    def at(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        a, b = a[:, None], b[:, None]
        return (1 - b) * ((1 - a) * c0 + a * c1) + b * ((1 - a) * c3 + a * c2)

    a0, a1, b0, b1 = decals[:, 2], decals[:, 3], decals[:, 4], decals[:, 5]
    return np.stack([at(a0, b0), at(a1, b0), at(a1, b1), at(a0, b1)], axis=1)


def _draw_lamps(img: np.ndarray, view: _View, lamp: tuple, depth: float) -> None:
    """The three lamps of a signal head, the lit one bright, if its front faces the camera."""
    _, centre_xy, facing, state = lamp
    cam = view.camera
    face_dir = float(view.rotate(facing))
    centre = view.to_camera(np.asarray(centre_xy)[None], 0.0)[0]
    if centre[0] < NEAR_M:
        return
    normal = np.array([np.cos(face_dir), np.sin(face_dir)])
    if float(normal @ -centre[:2]) <= 0:  # seen from behind: housing only
        return
    for code, z in LAMP_Z.items():
        p = centre + np.array([0.0, 0.0, z])
        lit = code == state
        radius = max(cam.fx * LAMP_RADIUS_M / p[0], 1.0 if lit else 0.5)
        colour = _fogged(LAMP_ON[code] if lit else LAMP_OFF, depth, 0.4 if lit else 1.0)
        centre_px = tuple(int(v) for v in _to_int(view.project(p)))
        cv2.circle(img, centre_px, int(round(radius * _ONE)), colour, -1, cv2.LINE_AA, SHIFT)


def _ring(view: _View, poly: np.ndarray, clip: bool) -> np.ndarray | None:
    if clip:
        poly = clip_near(poly)
        if len(poly) < 3:
            return None
    return _to_int(view.project(poly))


def _draw_objects(img: np.ndarray, view: _View, parts: _Parts, obj_depth: np.ndarray) -> None:
    """Painter's algorithm over objects (far → near); per part its visible faces, then decals."""
    if not parts.rows:
        return
    rows = np.array(parts.rows, dtype=np.float64)
    corners = _part_corners(view, rows)
    visible, shade = _face_shading(corners)
    cx = corners[:, :, 0]
    drawable = (cx.max(axis=1) > NEAR_M) & (cx.min(axis=1) < FAR_M) & ~view.outside_sides(corners)
    needs_clip = cx.min(axis=1) < NEAR_M
    obj_of = rows[:, 0].astype(int)
    # face colours: base × Lambert shade, hazed by the object's depth
    base = np.repeat(np.array(parts.side, dtype=np.float64)[:, None], 6, axis=1)
    base[:, _TOP_FACE] = np.array(parts.top, dtype=np.float64)
    haze = fog_factor(obj_depth)[obj_of][:, None, None]
    face_rgb = (base * shade[..., None]) * (1 - haze) + HAZE * haze
    face_rings = np.ascontiguousarray(_to_int(view.project(corners))[:, _FACES])  # (P,6,4,2)
    decals = np.array(parts.decals, dtype=np.float64).reshape(-1, 10)
    part_decals: dict[int, list[int]] = {}
    if len(decals):
        d_part, d_face = decals[:, 0].astype(int), decals[:, 1].astype(int)
        d_quads = _decal_corners(corners, decals)
        d_rings = np.ascontiguousarray(_to_int(view.project(d_quads)))
        d_haze = fog_factor(obj_depth)[obj_of[d_part]][:, None]
        emissive = decals[:, 9:10] > 0
        d_shade = np.where(emissive, 1.0, shade[d_part, d_face][:, None])
        d_haze = np.where(emissive, 0.5 * d_haze, d_haze)
        d_rgb = decals[:, 6:9] * d_shade * (1 - d_haze) + HAZE * d_haze
        for k in np.flatnonzero(visible[d_part, d_face]):
            part_decals.setdefault(int(d_part[k]), []).append(int(k))
    lamps = {lamp[0]: lamp for lamp in parts.lamps}
    by_obj: dict[int, list[int]] = {}
    for p in np.flatnonzero(drawable):
        by_obj.setdefault(int(obj_of[p]), []).append(int(p))
    for obj in np.argsort(-obj_depth, kind="stable"):
        obj = int(obj)
        for p in by_obj.get(obj, ()):
            clip = bool(needs_clip[p])
            for f in np.flatnonzero(visible[p]):
                ring = _ring(view, corners[p, _FACES[f]], True) if clip else face_rings[p, f]
                if ring is not None:
                    colour = tuple(face_rgb[p, f].tolist())
                    cv2.fillConvexPoly(img, ring, colour, cv2.LINE_AA, SHIFT)
            for k in part_decals.get(p, ()):
                ring = _ring(view, d_quads[k], True) if clip else d_rings[k]
                if ring is not None:
                    cv2.fillConvexPoly(img, ring, tuple(d_rgb[k].tolist()), cv2.LINE_AA, SHIFT)
        if obj in lamps:
            _draw_lamps(img, view, lamps[obj], float(obj_depth[obj]))


def _build_parts(
    view: _View,
    agent_boxes: np.ndarray,
    agent_types: np.ndarray,
    agent_ids: np.ndarray,
    signals: list,
) -> tuple[_Parts, np.ndarray]:
    """Parts of every visible agent and signal, and each object's distance (sorting, haze)."""
    parts = _Parts([], [], [], [], [])
    depths: list[float] = []
    cam = view.camera
    boxes = np.asarray(agent_boxes, dtype=np.float64)
    boxes = boxes.reshape(len(boxes), -1)[:, :6] if boxes.size else np.zeros((0, 6))
    if len(boxes):
        centres = view.to_camera(boxes[:, :2], 0.0)
        radius = 0.5 * np.hypot(boxes[:, 3], boxes[:, 4])
        rel = boxes[:, 2] - float(view.ego_pose[2])
        # the camera in each box's frame: a box around the camera (the ego itself) is skipped
        in_x = -(np.cos(rel) * centres[:, 0] + np.sin(rel) * centres[:, 1])
        in_y = np.sin(rel) * centres[:, 0] - np.cos(rel) * centres[:, 1]
        around = (np.abs(in_x) < 0.5 * boxes[:, 3]) & (np.abs(in_y) < 0.5 * boxes[:, 4])
        x, y = centres[:, 0], centres[:, 1]
        left = (cam.fx * y - cam.cx * x) / np.hypot(cam.fx, cam.cx)
        right = (-cam.fx * y - (cam.width - cam.cx) * x) / np.hypot(cam.fx, cam.width - cam.cx)
        seen = (x > NEAR_M - radius) & (x < FAR_M + radius) & (np.maximum(left, right) < radius)
        for i in np.flatnonzero(seen & ~around):
            box = boxes[i]
            obj = len(depths)
            depths.append(float(np.hypot(x[i], y[i])))
            kind, key = int(agent_types[i]), int(agent_ids[i])
            if kind == _VEHICLE:
                _vehicle_parts(parts, obj, box, _pick(CAR_PALETTE, key))
            elif kind in (_PEDESTRIAN, _BICYCLE):
                _person_parts(parts, obj, box, key, kind == _BICYCLE)
            else:
                _static_parts(parts, obj, box, kind)
    if signals:
        sig_cam = view.to_camera(np.array([xy for xy, _, _ in signals]), 0.0)
        for (xy, state, geometry), (x, y, _) in zip(signals, sig_cam, strict=True):
            if x < NEAR_M or x > FAR_M:
                continue  # only signals in front of the camera
            obj = len(depths)
            depths.append(float(np.hypot(x, y)))
            _signal_parts(parts, obj, view, xy, state, geometry)
    return parts, np.array(depths, dtype=np.float64)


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
    view = _View(camera, pose)
    # the flat ground layer is rasterised without anti-aliasing at ss× resolution and averaged
    # down: exact coverage for thin, far lines and no seams between adjacent road polygons
    ss = _supersampling(camera.width)
    fine = _View(_scaled(camera, ss), pose)
    ground = np.empty((camera.height * ss, camera.width * ss, 3), dtype=np.uint8)
    cv2.rectangle(ground, (0, 0), (ground.shape[1], ground.shape[0]), GRASS, -1)
    signal_layout = _signal_layout(map_patch, signals)
    groups = _ground_layers(map_patch, fine, _stop_lines(signal_layout))
    _draw_ground_polygons(ground, fine, groups)
    _draw_lane_markings(ground, fine, map_patch, camera.fx)
    if ss > 1:
        ground = cv2.resize(ground, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    img = _compose_sky_and_haze(ground, camera)
    parts, depths = _build_parts(view, agent_boxes, agent_types, agent_ids, signal_layout)
    _draw_objects(img, view, parts, depths)
    return img
