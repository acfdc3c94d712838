"""Per-scene drivable-area boundary segments for the road boundary loss (paper §III-E).

The drivable area (ROADBLOCK ∪ INTERSECTION ∪ CARPARK_AREA, navsim.md §2, the DAC set) around a
scene's ego is cut to a window of the local rear-axle frame and stored as straight segments::

    segments (S, 4) float32  [x0, y0, x1, y1], local frame (x forward, y left), metres
    kind     (S,)   int8     1 = a real road boundary edge (the loss's distance d is taken to these)
                             2 = an edge made by the window's clip box: it closes the polygon
                                 for the even-odd inside test but is not a road boundary
                             0 = padding (only in :func:`collate_segments`)

Exterior rings and holes both contribute, so the even-odd crossing number over kinds 1 and 2
is exactly the point-in-polygon test of the clipped area.

:func:`ensure_road_file` computes the segments of every scene of a cache once and keeps them at
:func:`road_path`, ``<derived cache>/<content hash>/road.npz`` (never in the scene cache, which
may be read-only or shared: drift/data/derived.py); :func:`load_road_file` reads them.
numpy + shapely only (no torch): the loss in ``components/losses/road.py`` does the tensor part.
"""

from __future__ import annotations

import io
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from tqdm import tqdm

from drift.data.atomic import atomic_write_bytes
from drift.data.cache import SceneCache
from drift.data.derived import derived_dir
from drift.data.geometry import global_to_local
from drift.data.map import MapLayers
from drift.data.scene import Scene
from drift.errors import CacheError, DriftError

log = logging.getLogger(__name__)

# (x_min, x_max, y_min, y_max) local metres. Forward 100 m covers the 4 s plan up to 25 m/s
# (90 km/h); 30 m behind and 60 m to each side keep a reversing or sharply turning plan in view.
DEFAULT_BOX = (-30.0, 100.0, -60.0, 60.0)
# Fixed padded width of a batch: a 130 m × 120 m urban window holds a few hundred edges (SUMO
# networks: 100–200), so 1024 leaves room for dense junctions before simplification kicks in.
DEFAULT_MAX_SEGMENTS = 1024
KIND_PAD, KIND_BOUNDARY, KIND_CLIP = 0, 1, 2
# Douglas–Peucker tolerances tried in turn (metres) when a window has too many segments: start
# well below a lane marking's width (5 cm) and double; beyond 3.2 m the geometry stops being a road.
SIMPLIFY_TOLERANCES = (0.05, 0.1, 0.2, 0.4, 0.8, 1.6, 3.2)
_ON_BOX_TOL = 1e-6  # metres: a clipped vertex lies on the box line up to float64 round-off
_MIN_SEGMENT = 1e-6  # metres: shorter edges are round-off duplicates of a vertex, dropped
PATCH_MARGIN_M = 1.0  # query radius beyond the farthest box corner (round-off safety)
# Morphological closing (mitre buffer out, then in): seals seams narrower than 2 × 5 cm between
# adjacent drivable polygons (float round-off where one polygon's vertex lies on another's edge,
# survey gaps) that the union would otherwise keep as boundary edges in the middle of the road.
# Rectilinear corners are kept exactly; on the embedded networks the area changes by < 0.05 m².
SEAM_CLOSING_M = 0.05

ROAD_FILE = "road.npz"
ROAD_FILE_VERSION = 1  # bump when the geometry recipe changes: old files are recomputed


@dataclass(frozen=True)
class RoadGeometry:
    """One scene's window: segments (S, 4) float32, kind (S,) int8, the simplify tolerance used
    (0.0 when none was needed)."""

    segments: np.ndarray
    kind: np.ndarray
    tolerance: float


def _check_box(box: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    x_min, x_max, y_min, y_max = (float(v) for v in box)
    if not (x_min < 0.0 < x_max and y_min < 0.0 < y_max):
        raise DriftError(
            f"road box {box}: need (x_min, x_max, y_min, y_max) with x_min < 0 < x_max and "
            "y_min < 0 < y_max (the ego at the origin)"
        )
    return x_min, x_max, y_min, y_max


def _ring_segments(
    geometry: shapely.Geometry, box: tuple[float, float, float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """All edges of the polygons in ``geometry`` (exteriors and holes), classified by kind."""
    parts = shapely.get_parts(geometry)
    polygons = parts[shapely.get_type_id(parts) == 3]  # clipping may leave lines/points: drop them
    if len(polygons) == 0:
        return np.zeros((0, 4), np.float32), np.zeros(0, np.int8)
    rings = shapely.get_rings(polygons)  # each polygon's exterior, then its holes
    coords, ring_of = shapely.get_coordinates(rings, return_index=True)
    same_ring = ring_of[1:] == ring_of[:-1]  # closed rings: consecutive vertices form the edges
    start, end = coords[:-1][same_ring], coords[1:][same_ring]
    keep = np.hypot(*(end - start).T) > _MIN_SEGMENT
    start, end = start[keep], end[keep]
    x_min, x_max, y_min, y_max = box
    on_box = np.zeros(len(start), dtype=bool)
    for axis, value in ((0, x_min), (0, x_max), (1, y_min), (1, y_max)):
        on_box |= (np.abs(start[:, axis] - value) < _ON_BOX_TOL) & (
            np.abs(end[:, axis] - value) < _ON_BOX_TOL
        )
    kind = np.where(on_box, KIND_CLIP, KIND_BOUNDARY).astype(np.int8)
    return np.concatenate([start, end], axis=1).astype(np.float32), kind


def road_geometry(
    scene: Scene,
    layers: MapLayers,
    box: tuple[float, float, float, float] = DEFAULT_BOX,
    max_segments: int = DEFAULT_MAX_SEGMENTS,
) -> RoadGeometry:
    """The clipped drivable area of ``scene`` as segments, simplified until it fits.

    ``layers`` is the full network map (``SceneCache.map(scene.map_name)``): it is queried around
    the ego with a radius that covers the whole box (the 100 m map patch does not reach the
    box's forward corners). Seams under 10 cm are closed (``SEAM_CLOSING_M``). Simplification
    (shapely ``simplify``, topology preserved) runs on the unclipped local area, so the clip edges
    stay exactly on the box.
    """
    x_min, x_max, y_min, y_max = box = _check_box(box)
    if max_segments < 4:
        raise DriftError(f"max_segments {max_segments}: need at least 4 (one clipped square)")
    radius = max(np.hypot(x, y) for x in (x_min, x_max) for y in (y_min, y_max)) + PATCH_MARGIN_M
    origin = np.asarray(scene.ego_pose, dtype=np.float64)
    area = layers.patch(origin[:2], radius).drivable_area()
    area = area.buffer(SEAM_CLOSING_M, join_style="mitre").buffer(
        -SEAM_CLOSING_M, join_style="mitre"
    )
    local = shapely.transform(area, lambda xy: global_to_local(xy, origin))
    clip_box = shapely.box(x_min, y_min, x_max, y_max)
    tolerance = 0.0
    segments, kind = _ring_segments(shapely.intersection(local, clip_box), box)
    for step in SIMPLIFY_TOLERANCES:
        if len(segments) <= max_segments:
            break
        tolerance = step
        simple = shapely.simplify(local, step, preserve_topology=True)
        segments, kind = _ring_segments(shapely.intersection(simple, clip_box), box)
    if len(segments) > max_segments:
        raise DriftError(
            f"scene {scene.token}: {len(segments)} drivable-boundary segments even after "
            f"simplifying at {tolerance} m, more than max_segments={max_segments}; raise it"
        )
    if tolerance > 0.0:
        log.info("scene %s: drivable boundary simplified at %.2f m", scene.token, tolerance)
    return RoadGeometry(segments, kind, tolerance)


def drivable_segments(
    scene: Scene,
    layers: MapLayers,
    box: tuple[float, float, float, float] = DEFAULT_BOX,
    max_segments: int = DEFAULT_MAX_SEGMENTS,
) -> tuple[np.ndarray, np.ndarray]:
    """(segments (S, 4) float32 [x0, y0, x1, y1] local frame, kind (S,) int8) of one scene.

    box = (x_min, x_max, y_min, y_max) in the local rear-axle frame; see :func:`road_geometry`.
    """
    geometry = road_geometry(scene, layers, box, max_segments)
    return geometry.segments, geometry.kind


def collate_segments(items: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Pad per-scene (segments (S_i, 4), kind (S_i,)) to (B, S_max, 4) float32, (B, S_max) int8.

    Padding rows are zeros with kind 0; S_max ≥ 1 so a batch of map-less scenes keeps a
    non-empty segment axis (every row is padding, the loss skips such scenes).
    """
    width = max([1, *(len(kind) for _, kind in items)])
    segments = np.zeros((len(items), width, 4), dtype=np.float32)
    kinds = np.zeros((len(items), width), dtype=np.int8)
    for i, (seg, kind) in enumerate(items):
        segments[i, : len(kind)] = seg
        kinds[i, : len(kind)] = kind
    return segments, kinds


# ---- the per-cache file ------------------------------------------------------------------------
def road_path(cache_dir: str | Path) -> Path:
    """Where the road segments of a scene cache live: the one place writer and readers ask."""
    return derived_dir(cache_dir) / ROAD_FILE


def _read_header(path: Path) -> dict | None:
    try:
        with np.load(path, allow_pickle=False) as data:
            return {
                "version": int(data["version"]),
                "content_hash": str(data["content_hash"]),
                "box": tuple(float(v) for v in data["box"]),
                "max_segments": int(data["max_segments"]),
            }
    except (OSError, ValueError, KeyError):
        return None  # unreadable or from another layout: recomputed


def ensure_road_file(
    cache_dir: str | Path,
    progress: bool = True,
    box: tuple[float, float, float, float] = DEFAULT_BOX,
    max_segments: int = DEFAULT_MAX_SEGMENTS,
) -> Path:
    """:func:`road_path` with every scene's segments; computed once, reused while it matches.

    The file is reused when its content hash, box, max_segments and format version all match the
    cache and the request; otherwise it is recomputed (written atomically). Arrays: ``tokens``
    (N,) str, ``offsets`` (N + 1,) int64 into the flat ``segments`` (ΣS, 4) float32 and ``kind``
    (ΣS,) int8, ``tolerance`` (N,) float32 (simplify tolerance per scene, 0 = none), plus
    ``content_hash``, ``box`` (4,), ``max_segments`` and ``version``.
    """
    cache = SceneCache(cache_dir)
    box = _check_box(box)
    path = road_path(cache_dir)
    wanted = {
        "version": ROAD_FILE_VERSION,
        "content_hash": cache.content_hash,
        "box": box,
        "max_segments": int(max_segments),
    }
    if path.exists() and _read_header(path) == wanted:
        return path
    tokens, offsets, segments, kinds, tolerances = [], [0], [], [], []
    # a with block: an interrupt closes the bar, so the line after it starts on its own line
    with tqdm(cache, total=len(cache), desc="road segments", disable=not progress) as scenes:
        for scene in scenes:
            geometry = road_geometry(scene, cache.map(scene.map_name), box, max_segments)
            tokens.append(scene.token)
            segments.append(geometry.segments)
            kinds.append(geometry.kind)
            tolerances.append(geometry.tolerance)
            offsets.append(offsets[-1] + len(geometry.kind))
    simplified = sum(t > 0 for t in tolerances)
    if simplified:
        log.info(
            "%s: %d of %d scenes simplified to fit %d segments",
            path,
            simplified,
            len(tokens),
            max_segments,
        )
    buffer = io.BytesIO()
    np.savez(
        buffer,
        tokens=np.asarray(tokens, dtype=str),
        offsets=np.asarray(offsets, dtype=np.int64),
        segments=np.concatenate([np.zeros((0, 4), np.float32), *segments]),
        kind=np.concatenate([np.zeros(0, np.int8), *kinds]),
        tolerance=np.asarray(tolerances, dtype=np.float32),
        content_hash=np.asarray(cache.content_hash),
        box=np.asarray(box, dtype=np.float64),
        max_segments=np.asarray(max_segments, dtype=np.int64),
        version=np.asarray(ROAD_FILE_VERSION, dtype=np.int64),
    )
    atomic_write_bytes(path, buffer.getvalue())
    return path


class RoadSegments:
    """Read access to a ``road.npz``: ``get(token)`` → (segments (S, 4) float32, kind (S,) int8)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            with np.load(self.path, allow_pickle=False) as data:
                self.segments = data["segments"]
                self.kind = data["kind"]
                self.offsets = data["offsets"]
                self.tolerance = data["tolerance"]
                self.content_hash = str(data["content_hash"])
                self.box = tuple(float(v) for v in data["box"])
                tokens = [str(t) for t in data["tokens"]]
        except (OSError, ValueError, KeyError) as exc:
            raise CacheError(
                f"{self.path}: unreadable road file ({type(exc).__name__}); delete it and rerun"
            ) from None
        self._index = {token: i for i, token in enumerate(tokens)}

    def __len__(self) -> int:
        return len(self._index)

    def __contains__(self, token: str) -> bool:
        return token in self._index

    def get(self, token: str) -> tuple[np.ndarray, np.ndarray]:
        try:
            i = self._index[token]
        except KeyError:
            raise CacheError(
                f"{self.path}: no road segments for scene {token!r}; rerun ensure_road_file"
            ) from None
        lo, hi = self.offsets[i], self.offsets[i + 1]
        return self.segments[lo:hi], self.kind[lo:hi]

    def simplify_tolerance(self, token: str) -> float:
        """The Douglas–Peucker tolerance (m) this scene's boundary needed to fit; 0 = exact."""
        if token not in self._index:
            self.get(token)  # raises the one-line error
        return float(self.tolerance[self._index[token]])


def load_road_file(cache_dir: str | Path) -> RoadSegments:
    """The road segments of a cache; raises when the file is missing or stale (other content)."""
    cache = SceneCache(cache_dir)
    path = road_path(cache_dir)
    if not path.exists():
        raise CacheError(f"{path}: no road file; call ensure_road_file({str(cache.root)!r}) first")
    road = RoadSegments(path)
    if road.content_hash != cache.content_hash:
        raise CacheError(
            f"{path}: computed for another cache content ({road.content_hash[:12]} vs "
            f"{cache.content_hash[:12]}); rerun ensure_road_file"
        )
    return road
