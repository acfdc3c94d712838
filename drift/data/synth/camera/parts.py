"""Hexahedral parts of the semantic camera's objects, drawn far to near (painter's algorithm).

``Parts`` collects the parts, decals and signal lamps that ``camera.objects`` builds for agents
and traffic lights; ``draw_objects`` shades (Lambert, back-face culled), hazes and fills them.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from drift.data.synth.camera.style import (
    AMBIENT,
    DIFFUSE,
    FAR_M,
    HAZE,
    LAMP_OFF,
    LAMP_ON,
    LAMP_RADIUS_M,
    LAMP_Z,
    LIGHT_DIR,
    NEAR_M,
    ONE,
    SHIFT,
)
from drift.data.synth.camera.view import View, clip_near, fog_factor, fogged, to_int

# faces of an 8-corner part: bottom corners 0-3 (FL, FR, RR, RL), top corners 4-7 (same order)
_FACES = np.array(
    [[4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7], [0, 3, 2, 1]],
    dtype=np.intp,
)
_TOP_FACE = 0


@dataclass
class Parts:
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
FRONT, RIGHT, REAR, LEFT = 1, 2, 3, 4
SIDES = (FRONT, RIGHT, REAR, LEFT)


def _part_corners(view: View, rows: np.ndarray) -> np.ndarray:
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


def _draw_lamps(img: np.ndarray, view: View, lamp: tuple, depth: float) -> None:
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
        colour = fogged(LAMP_ON[code] if lit else LAMP_OFF, depth, 0.4 if lit else 1.0)
        centre_px = tuple(int(v) for v in to_int(view.project(p)))
        cv2.circle(img, centre_px, int(round(radius * ONE)), colour, -1, cv2.LINE_AA, SHIFT)


def _ring(view: View, poly: np.ndarray, clip: bool) -> np.ndarray | None:
    if clip:
        poly = clip_near(poly)
        if len(poly) < 3:
            return None
    return to_int(view.project(poly))


def draw_objects(img: np.ndarray, view: View, parts: Parts, obj_depth: np.ndarray) -> None:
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
    face_rings = np.ascontiguousarray(to_int(view.project(corners))[:, _FACES])  # (P,6,4,2)
    decals = np.array(parts.decals, dtype=np.float64).reshape(-1, 10)
    part_decals: dict[int, list[int]] = {}
    if len(decals):
        d_part, d_face = decals[:, 0].astype(int), decals[:, 1].astype(int)
        d_quads = _decal_corners(corners, decals)
        d_rings = np.ascontiguousarray(to_int(view.project(d_quads)))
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
