"""NAVSIM / OpenScene file formats: key sets, names and the pose conventions (navsim.md §1–2).

Shared by the reader (``logs.py``, ``source.py``) and the writer (``export.py``) so that both
sides of the round trip use one definition of every key and every transform.
"""

from __future__ import annotations

import math

import numpy as np

from drift.data.geometry import wrap_angle

# navsim.md §1.2: the keys of one frame of an OpenScene log pickle, exactly
FRAME_KEYS = (
    "token",
    "timestamp",
    "log_name",
    "log_token",
    "scene_name",
    "scene_token",
    "frame_idx",
    "map_location",
    "roadblock_ids",
    "vehicle_name",
    "can_bus",
    "lidar_path",
    "lidar2ego_translation",
    "lidar2ego_rotation",
    "ego2global_translation",
    "ego2global_rotation",
    "ego2global",
    "lidar2ego",
    "lidar2global",
    "ego_dynamic_state",
    "driving_command",
    "traffic_lights",
    "cams",
    "sample_prev",
    "sample_next",
    "anns",
    "occ_gt_final_path",
    "flow_gt_final_path",
)
# navsim.md §1.2: the keys NAVSIM reads (marked *); "anns" is absent for test-only data
READ_KEYS = (
    "token",
    "timestamp",
    "log_name",
    "scene_token",
    "map_location",
    "roadblock_ids",
    "lidar_path",
    "ego2global_translation",
    "ego2global_rotation",
    "ego_dynamic_state",
    "driving_command",
    "traffic_lights",
    "cams",
)
ANNOTATION_KEYS = ("gt_boxes", "gt_names", "gt_velocity_3d", "instance_tokens", "track_tokens")
# navsim.md §1.2 / §1.5: the eight cameras and the keys of one camera entry
CAMERAS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
CAMERA_KEYS = (
    "data_path",
    "sensor2lidar_rotation",
    "sensor2lidar_translation",
    "cam_intrinsic",
    "distortion",
)
NUPLAN_IMAGE_SIZE = (1920, 1080)  # navsim.md §1.5: W × H of every nuPlan camera
MAP_VERSION = "nuplan-maps-v1.0"  # navsim.md §1.1: the map package name and its JSON file
# navsim.md §1.6: NavSimScenario aliases this map name
MAP_ALIASES = {"las_vegas": "us-nv-las-vegas-strip"}
# navsim.md §2: the four nuPlan locations (GPKGMapsDB loads all four at start)
NUPLAN_LOCATIONS = (
    "sg-one-north",
    "us-ma-boston",
    "us-nv-las-vegas-strip",
    "us-pa-pittsburgh-hazelwood",
)
# navsim.md §2: <location>/<version>/map.gpkg of the v1.0 map package (the per-location versions
# of nuplan-maps-v1.0.json; nuPlan builds the path from them and checks nothing else)
NUPLAN_MAP_VERSIONS = {
    "sg-one-north": "9.17.1964",
    "us-ma-boston": "9.12.1817",
    "us-nv-las-vegas-strip": "9.15.1915",
    "us-pa-pittsburgh-hazelwood": "9.17.1937",
}
# navsim.md §2: the UTM zone of each location (the projectedCoordSystem of its map), as proj
# strings (EPSG:32648, 32619, 32611, 32617: WGS 84 / UTM north)
NUPLAN_UTM_CRS = {
    "sg-one-north": "+proj=utm +zone=48 +datum=WGS84 +units=m +no_defs",
    "us-ma-boston": "+proj=utm +zone=19 +datum=WGS84 +units=m +no_defs",
    "us-nv-las-vegas-strip": "+proj=utm +zone=11 +datum=WGS84 +units=m +no_defs",
    "us-pa-pittsburgh-hazelwood": "+proj=utm +zone=17 +datum=WGS84 +units=m +no_defs",
}
LOGS_DIR = "navsim_logs"  # navsim.md §1.1: OPENSCENE_DATA_ROOT/navsim_logs/<split>/<log>.pkl
SENSORS_DIR = "sensor_blobs"  # navsim.md §1.1: .../sensor_blobs/<split>/<log>/<CAM>/<tok>.jpg
# navsim.md §1.7: the data split each standard NAVSIM split reads its logs from
DATA_SPLITS = {"navtrain": "trainval", "navtest": "test", "navmini": "mini"}
DATA_SPLITS |= {s: s for s in ("trainval", "test", "mini")}  # all_scenes splits (§1.7)


# pyquaternion Quaternion.is_unit: no normalisation while |1 - sum of squares| < 1e-14
UNIT_TOLERANCE = 1e-14
# what quaternion_of_yaw may write: far enough inside that tolerance that no summation order
# (pyquaternion sums with np.dot) takes it past, so NAVSIM decodes the raw formula too
WRITE_TOLERANCE = 8e-15


def yaw_of_quaternion(q: np.ndarray | list[float]) -> float:
    """Yaw of a (w, x, y, z) quaternion as NAVSIM takes it: the first element of pyquaternion's
    ``yaw_pitch_roll`` (navsim.md §1.2), computed here with the same formula and operation order
    (pyquaternion normalises only non-unit quaternions: ``is_unit``, |1 - sum of squares| <
    1e-14)."""
    w, x, y, z = (float(v) for v in q)
    squares = w * w + x * x + y * y + z * z
    if not abs(1.0 - squares) < UNIT_TOLERANCE and squares > 0:  # Quaternion._normalise
        norm = math.sqrt(squares)
        w, x, y, z = w / norm, x / norm, y / norm, z / norm
    return math.atan2(2 * (w * z - x * y), 1 - 2 * (y * y + z * z))


def quaternion_of_yaw(heading: float, search_ulps: int = 8) -> tuple[np.ndarray, bool]:
    """(w, 0, 0, z) quaternion of a heading and whether :func:`yaw_of_quaternion` returns the
    heading bit-exactly: the export → read round trip then keeps the pose bit-identical.

    First the float64 quaternions within ``search_ulps`` of (cos h/2, sin h/2), nearest first.
    Near ±π/2 the decoded yaw hardly depends on w, so none of them may hit; then for each z
    within ``search_ulps`` ulps the w that atan2 maps to the heading is solved for, and of the
    w that decode exactly the one nearest unit norm is taken, if within :data:`WRITE_TOLERANCE`.
    A few headings have no such quaternion; they keep the rounded one, off by ≤ 1 ulp (the
    export's summary counts them)."""
    w0, z0 = math.cos(heading / 2), math.sin(heading / 2)
    sw, sz = float(np.spacing(w0)), float(np.spacing(z0))
    for radius in range(search_ulps + 1):
        for dw in range(-radius, radius + 1):
            ring = range(-radius, radius + 1) if abs(dw) == radius else (-radius, radius)
            for dz in ring:
                q = np.array([w0 + dw * sw, 0.0, 0.0, z0 + dz * sz])
                if yaw_of_quaternion(q) == heading:
                    return q, True
    for dz in sorted(range(-search_ulps, search_ulps + 1), key=abs):
        q = _solve_w(heading, z0 + dz * sz)
        if q is not None:
            return q, True
    return np.array([w0, 0.0, 0.0, z0]), False


def _solve_w(heading: float, z: float) -> np.ndarray | None:
    """(w, 0, 0, z) that decodes to ``heading`` with w nearest unit norm, or None."""
    c = math.cos(heading)
    if z == 0 or c == 0 or z * z >= 1:
        return None
    d = 1 - 2 * (z * z)  # the atan2 denominator, as yaw_of_quaternion computes it
    solved = d * (math.sin(heading) / c) / (2 * z)  # atan2(2 w z, d) = heading
    if not math.isfinite(solved) or solved <= 0:
        return None

    def hits(w: float) -> bool:  # yaw_of_quaternion's formula, before any normalisation
        return math.atan2(2 * (w * z - 0.0 * 0.0), 1 - 2 * (0.0 * 0.0 + z * z)) == heading

    step = float(np.spacing(solved))
    hit = next((w for k in (0, -1, 1, -2, 2, -3, 3) if hits(w := solved + k * step)), None)
    if hit is None:
        return None
    # w of unit norm; the w that decode exactly form an interval (yaw is monotone in w): bisect
    # from the hit towards unit norm for its nearest end, in ulps (positive floats order as ints)
    unit = math.sqrt(1 - z * z)
    near, far = np.float64(unit).view(np.int64), np.float64(hit).view(np.int64)
    if hits(unit):
        far = near
    while abs(int(far) - int(near)) > 1:
        mid = (int(far) + int(near)) // 2
        if hits(float(np.int64(mid).view(np.float64))):
            far = np.int64(mid)
        else:
            near = np.int64(mid)
    q = np.array([float(np.int64(far).view(np.float64)), 0.0, 0.0, z])
    if abs(1.0 - float(q @ q)) >= WRITE_TOLERANCE or yaw_of_quaternion(q) != heading:
        return None
    return q


def local_to_global_boxes(local: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """navsim.md §1.6: box (x, y, yaw) in the ego frame → global: rotate by the ego heading, add
    the rear-axle position, heading = wrap(yaw + θₑ). ``local`` (n, 3) → (n, 3)."""
    x0, y0, h0 = (float(v) for v in ego_pose)
    c, s = math.cos(h0), math.sin(h0)
    gx = x0 + (c * local[:, 0] - s * local[:, 1])
    gy = y0 + (s * local[:, 0] + c * local[:, 1])
    heading = wrap_angle(local[:, 2] + h0)
    return np.column_stack([gx, gy, heading])


def global_to_local_boxes(boxes: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """Inverse of :func:`local_to_global_boxes` as OpenScene writes annotations (navsim.md §1.2):
    rotate (x, y) − ego by −θₑ; yaw = global yaw − ego yaw, not wrapped. (n, 3) → (n, 3)."""
    x0, y0, h0 = (float(v) for v in ego_pose)
    c, s = math.cos(h0), math.sin(h0)
    dx, dy = boxes[:, 0] - x0, boxes[:, 1] - y0
    return np.column_stack([c * dx + s * dy, -s * dx + c * dy, boxes[:, 2] - h0])


def rotate(vectors: np.ndarray, angle: float) -> np.ndarray:
    """(n, 2) vectors rotated counter-clockwise by ``angle``."""
    c, s = math.cos(angle), math.sin(angle)
    return np.column_stack(
        [c * vectors[:, 0] - s * vectors[:, 1], s * vectors[:, 0] + c * vectors[:, 1]]
    )


def numeric_order(ids: list[str]) -> list[str]:
    """Ids sorted as integers where they are (nuPlan fids), else as strings."""
    return sorted(ids, key=lambda i: (0, int(i), "") if i.isdigit() else (1, 0, i))
