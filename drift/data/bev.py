"""Privileged bird's-eye-view rasters: what a perfect perception stack sees at the current frame.

One scene → a multi-hot uint8 raster (C, H, W) in the local rear-axle frame of the current ego
pose, one layer per channel (a pixel may be in several layers, unlike a label map, so a car on
the road keeps both). The semantic classes are NAVSIM TransFuser's ``bev_semantic_classes``
(navsim agents/transfuser/transfuser_config.py), then the route and the agent history:

    0 road              LANE and INTERSECTION polygons                     (TransFuser class 1)
    1 walkways          WALKWAY polygons                                   (TransFuser class 2)
    2 centerline        LANE and LANE_CONNECTOR baseline paths, 1 px lines (TransFuser class 3)
    3 static_objects    czone sign, barrier, traffic cone, generic object  (TransFuser class 4)
    4 vehicles          vehicle boxes, and bicycles (TransFuser draws no    (TransFuser class 5)
                        bicycle; a perfect perception stack does not miss them)
    5 pedestrians       pedestrian boxes                                   (TransFuser class 6)
    6 route             polygons of the route's lanes and lane connectors (``route_lane_ids``)
    7 agents_-1.5s      boxes of the moving agents (vehicles, bicycles, pedestrians) at history
    8 agents_-1.0s      frames 0, 1, 2, drawn where they were, in the *current* ego frame, so
    9 agents_-0.5s      that their motion shows; channels 3–5 hold the current frame (3)

The history choice: the current frame in full (channels 3–5), the older frames as one channel
each of moving agents (static objects do not move). Only frames 0 … CURRENT_FRAME are read: no
future agent box and no expert trajectory enters a raster. The route is navigation input (the
lanes the ego is routed along, as a navigation system gives), not the driven trajectory.

Geometry (:class:`BevSpec`): ``height`` × ``width`` pixels covering ``ahead_m`` in front of the
rear axle to ``behind_m`` behind it, and ``lateral_m`` to each side. Row 0 is the far front, so
forward is up; column 0 is the left edge (+y), so left is left. The default, 64 × 64 px over
64 m × 64 m (1 m per pixel, 56 m ahead, 8 m behind, ±32 m), is small for CPUs; TransFuser's own
raster is :data:`TRANSFUSER_SPEC`. Polygons are filled by OpenCV (``cv2.fillPoly``, sub-pixel
vertices).

:func:`ensure_bev_file` rasterizes every scene of a cache once into the derived-data cache
(``<derived cache>/<content hash>/bev.npz``, drift/data/derived.py), recomputed when the spec,
the channel list or the cache content differ; :class:`BevRasters` serves one scene's raster.
"""

from __future__ import annotations

import io
import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from drift.data.atomic import atomic_write_bytes
from drift.data.cache import SceneCache
from drift.data.derived import derived_dir
from drift.data.geometry import box_corners, global_to_local
from drift.data.map import INTERSECTION, LANE, LANE_CONNECTOR, WALKWAY, MapLayers
from drift.data.scene import AGENT_TYPES, CURRENT_FRAME, FRAME_INTERVAL_S, Scene
from drift.errors import CacheError, DriftError

HISTORY_FRAMES = tuple(range(CURRENT_FRAME))  # 0, 1, 2: the frames before the current one
BEV_CHANNELS = (
    "road", "walkways", "centerline", "static_objects", "vehicles", "pedestrians", "route",
    *(f"agents_{(f - CURRENT_FRAME) * FRAME_INTERVAL_S:+.1f}s" for f in HISTORY_FRAMES),
)  # fmt: skip
CHANNEL = {name: i for i, name in enumerate(BEV_CHANNELS)}
# TransFuser bev_semantic_classes 4–6 by NAVSIM annotation class (AGENT_TYPES indices)
_TYPE = {name: i for i, name in enumerate(AGENT_TYPES)}
STATIC_TYPES = tuple(_TYPE[n] for n in ("czone_sign", "barrier", "traffic_cone", "generic_object"))
VEHICLE_TYPES = (_TYPE["vehicle"], _TYPE["bicycle"])
PEDESTRIAN_TYPES = (_TYPE["pedestrian"],)
MOVING_TYPES = VEHICLE_TYPES + PEDESTRIAN_TYPES
SHIFT = 4  # cv2 fractional bits: vertices at 1/16 px
PATCH_MARGIN_M = 5.0  # map query radius beyond the farthest raster corner (objects straddling it)

BEV_FILE = "bev.npz"
BEV_FILE_VERSION = 1  # bump when the rasterization recipe changes: old files are recomputed


@dataclass(frozen=True)
class BevSpec:
    """The raster's pixels and extent (metres, local rear-axle frame: x forward, y left)."""

    height: int = 64  # rows, along x
    width: int = 64  # columns, along y
    ahead_m: float = 56.0  # x of the top edge
    behind_m: float = 8.0  # −x of the bottom edge: the ego 8 px above the bottom at 1 m / px
    lateral_m: float = 32.0  # |y| of the side edges

    def __post_init__(self) -> None:
        for name in ("height", "width"):  # config values may come as other number types
            object.__setattr__(self, name, int(getattr(self, name)))
        for name in ("ahead_m", "behind_m", "lateral_m"):
            object.__setattr__(self, name, float(getattr(self, name)))
        if self.height < 1 or self.width < 1:
            raise DriftError(f"BEV raster {self.height}×{self.width} px: both sizes must be ≥ 1")
        if not (self.ahead_m > 0 and self.behind_m >= 0 and self.lateral_m > 0):
            raise DriftError(
                f"BEV extent ahead_m={self.ahead_m}, behind_m={self.behind_m}, lateral_m="
                f"{self.lateral_m}: need ahead_m > 0, behind_m ≥ 0, lateral_m > 0"
            )

    @classmethod
    def from_args(cls, args: dict[str, Any]) -> BevSpec:
        """The spec of an encoder's arguments (its keys named as these fields; others ignored)."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in args.items() if k in names})

    @property
    def metres_per_pixel(self) -> tuple[float, float]:
        """(along x per row, along y per column)."""
        return (self.ahead_m + self.behind_m) / self.height, 2 * self.lateral_m / self.width

    @property
    def shape(self) -> tuple[int, int, int]:
        return len(BEV_CHANNELS), self.height, self.width

    def to_pixels(self, local_xy: np.ndarray) -> np.ndarray:
        """(..., 2) local (x, y) metres → (..., 2) continuous (column, row), pixel centres at
        integers (OpenCV's convention)."""
        row_m, col_m = self.metres_per_pixel
        col = (self.lateral_m - local_xy[..., 1]) / col_m - 0.5
        row = (self.ahead_m - local_xy[..., 0]) / row_m - 0.5
        return np.stack([col, row], axis=-1)

    def ego_pixel(self) -> tuple[int, int]:
        """(row, column) of the pixel holding the rear axle."""
        col, row = self.to_pixels(np.zeros(2)) + 0.5
        return int(np.floor(row)), int(np.floor(col))


# TransFuser's BEV semantic map: bev_pixel_height = lidar_resolution_height // 2 = 128, width 256,
# 0.25 m per pixel (navsim.md §5.1: the LiDAR BEV covers ±32 m at 4 px/m; the semantic map is its
# forward half): 32 m ahead, none behind, ±32 m
TRANSFUSER_SPEC = BevSpec(height=128, width=256, ahead_m=32.0, behind_m=0.0, lateral_m=32.0)


def _fill(layer: np.ndarray, polygons: list[np.ndarray], spec: BevSpec, origin: np.ndarray) -> None:
    """Fill global (P, 2) polygons, one call each (one call with all of them would leave their
    overlaps empty: OpenCV fills a set of contours even-odd)."""
    for polygon in polygons:
        if len(polygon) < 3:
            continue
        points = spec.to_pixels(global_to_local(np.asarray(polygon)[:, :2], origin))
        cv2.fillPoly(
            layer, [np.round(points * (1 << SHIFT)).astype(np.int32)], 1, cv2.LINE_8, SHIFT
        )


def _lines(layer: np.ndarray, lines: list[np.ndarray], spec: BevSpec, origin: np.ndarray) -> None:
    pixels = [
        np.round(
            spec.to_pixels(global_to_local(np.asarray(line)[:, :2], origin)) * (1 << SHIFT)
        ).astype(np.int32)
        for line in lines
        if len(line) >= 2
    ]
    if pixels:
        cv2.polylines(layer, pixels, False, 1, 1, cv2.LINE_8, SHIFT)


def _boxes(scene: Scene, frame: int, types: tuple[int, ...]) -> list[np.ndarray]:
    """Global corners (4, 2) of the agents of ``types`` at a history frame."""
    if frame > CURRENT_FRAME:
        raise ValueError(f"frame {frame} is in the future (current frame {CURRENT_FRAME})")
    boxes, _, kind, _ = scene.agents_at(frame)
    return list(box_corners(boxes[np.isin(kind, types)]))


def rasterize(scene: Scene, layers: MapLayers, spec: BevSpec = BevSpec()) -> np.ndarray:
    """(C, H, W) uint8 0/1 raster of ``scene`` (channels :data:`BEV_CHANNELS`).

    ``layers``: the scene's network map (``SceneCache.map(scene.map_name)``), queried around the
    rear axle with a radius covering the raster's corners.
    """
    origin = np.asarray(scene.ego_pose, dtype=np.float64)
    corner = np.hypot(max(spec.ahead_m, spec.behind_m), spec.lateral_m)
    patch = layers.patch(origin[:2], corner + PATCH_MARGIN_M)
    raster = np.zeros(spec.shape, dtype=np.uint8)
    lanes = list(patch.lanes.values())
    road = [lane.polygon for lane in lanes if lane.layer == LANE]
    road += [area.polygon for area in patch.areas_of(INTERSECTION)]
    _fill(raster[CHANNEL["road"]], road, spec, origin)
    _fill(raster[CHANNEL["walkways"]], [a.polygon for a in patch.areas_of(WALKWAY)], spec, origin)
    centerlines = [lane.centerline for lane in lanes if lane.layer in (LANE, LANE_CONNECTOR)]
    _lines(raster[CHANNEL["centerline"]], centerlines, spec, origin)
    route = set(scene.route_lane_ids)
    _fill(
        raster[CHANNEL["route"]], [lane.polygon for lane in lanes if lane.id in route], spec, origin
    )
    for name, types in (
        ("static_objects", STATIC_TYPES),
        ("vehicles", VEHICLE_TYPES),
        ("pedestrians", PEDESTRIAN_TYPES),
    ):
        _fill(raster[CHANNEL[name]], _boxes(scene, CURRENT_FRAME, types), spec, origin)
    for frame, name in zip(HISTORY_FRAMES, BEV_CHANNELS[-len(HISTORY_FRAMES) :], strict=True):
        _fill(raster[CHANNEL[name]], _boxes(scene, frame, MOVING_TYPES), spec, origin)
    return raster


# ---- the per-cache file ------------------------------------------------------------------------
def bev_path(cache_dir: str | Path) -> Path:
    """Where the BEV rasters of a scene cache live: the one place writer and readers ask."""
    return derived_dir(cache_dir) / BEV_FILE


def _header(content_hash: str, spec: BevSpec) -> dict:
    return {
        "version": BEV_FILE_VERSION,
        "content_hash": content_hash,
        "spec": asdict(spec),
        "channels": list(BEV_CHANNELS),
    }


def _read_header(path: Path) -> dict | None:
    try:
        with np.load(path, allow_pickle=False) as data:
            return json.loads(str(data["header"]))
    except (OSError, ValueError, KeyError):
        return None  # unreadable or from another layout: recomputed


def ensure_bev_file(
    cache_dir: str | Path, spec: BevSpec = BevSpec(), progress: bool = True
) -> Path:
    """:func:`bev_path` with every scene's raster; computed once, reused while its header
    (format version, content hash, spec, channel list) matches, else recomputed and written
    atomically. Arrays: ``tokens`` (N,) str, ``packed`` (N, C, H, ⌈W/8⌉) uint8 (the 0/1 rasters
    bit-packed along W, np.packbits), ``header`` (JSON str)."""
    cache = SceneCache(cache_dir)
    path = bev_path(cache_dir)
    wanted = _header(cache.content_hash, spec)
    if path.exists() and _read_header(path) == wanted:
        return path
    tokens, packed = [], []
    with tqdm(cache, total=len(cache), desc="BEV rasters", disable=not progress) as scenes:
        for scene in scenes:
            tokens.append(scene.token)
            packed.append(np.packbits(rasterize(scene, cache.map(scene.map_name), spec), axis=-1))
    empty = np.zeros((0, *spec.shape[:2], (spec.width + 7) // 8), np.uint8)
    buffer = io.BytesIO()
    np.savez(
        buffer,
        tokens=np.asarray(tokens, dtype=str),
        packed=np.stack(packed) if packed else empty,
        header=np.asarray(json.dumps(wanted)),
    )
    atomic_write_bytes(path, buffer.getvalue())
    return path


class BevRasters:
    """Read access to a ``bev.npz``: ``get(token)`` → (C, H, W) uint8 0/1."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            with np.load(self.path, allow_pickle=False) as data:
                self.packed = data["packed"]
                self.header = json.loads(str(data["header"]))
                tokens = [str(t) for t in data["tokens"]]
            self.spec = BevSpec(**self.header["spec"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise CacheError(
                f"{self.path}: unreadable BEV file ({type(exc).__name__}); delete it and rerun"
            ) from None
        self._index = {token: i for i, token in enumerate(tokens)}

    def __len__(self) -> int:
        return len(self._index)

    def get(self, token: str) -> np.ndarray:
        if token not in self._index:
            raise CacheError(
                f"{self.path}: no BEV raster of scene {token!r}; rerun ensure_bev_file"
            )
        packed = self.packed[self._index[token]]
        return np.unpackbits(packed, axis=-1, count=self.spec.width)


def load_bev(cache_dir: str | Path, spec: BevSpec = BevSpec(), progress: bool = True) -> BevRasters:
    """The rasters of a cache at ``spec``, computed first where missing or stale."""
    return BevRasters(ensure_bev_file(cache_dir, spec, progress))
