"""nuPlan-style GeoPackage maps (navsim.md §2) for :class:`drift.data.map.MapLayers`.

:func:`write_gpkg` exports a map in nuPlan's GPKG layout (layer and column names of navsim.md §2);
:func:`read_gpkg` reads such a file back, and also reads the real nuPlan maps
(``maps/<location>/<version>/map.gpkg``), the way ``nuplan/database/maps_db/gpkg_mapsdb.py`` and
``nuplan/common/maps/nuplan_map/*.py`` interpret them.

Coordinates. Our map coordinates are local metres; ``MapLayers.crs`` is the projected CRS and
``origin_offset`` the vector to add to get CRS coordinates. The writer stores the local coordinates
unchanged and declares the CRS in which *they* are correct (:func:`local_crs`: the same projection
with shifted false easting/northing), both as the layers' CRS and as ``meta``'s
``projectedCoordSystem``. A reader that, like nuPlan, reprojects every layer to
``projectedCoordSystem`` therefore gets our local coordinates back bit-exactly (no transform runs).

Ids. nuPlan objects are identified by their integer ``fid``; our ids are decimal strings of
integers. The writer writes ``fid = int(id)``, the reader uses ``str(fid)`` (navsim.md §2).

Geometry types. Every layer nuPlan reads is a geometry layer (``GPKGMapsDB.load_vector_layer``
calls ``to_crs`` on each), of the type the real maps have (:data:`GEOMETRY_TYPES`): lane
connectors are linestrings (their baseline path), their polygons live in
``gen_lane_connectors_scaled_width_polygons``.

Extra columns. Besides nuPlan's columns the writer adds ``name`` (our source ids) and, on lanes,
``width``; the ``meta`` table gets ``drift_*`` rows with the original ``crs``/``origin_offset``.
Real nuPlan maps lack them and the reader falls back to ``str(fid)`` names, width = polygon area /
baseline length, ``crs`` = ``projectedCoordSystem`` and ``origin_offset`` = (0, 0).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable
from decimal import Decimal
from pathlib import Path
from typing import Any

import numpy as np
import pyogrio
import pyogrio.errors
import pyogrio.raw
import pyproj
import shapely
import shapely.errors
from pyproj.exceptions import CRSError as ProjCRSError

from drift.data.map import (
    CARPARK_AREA,
    CROSSWALK,
    INTERSECTION,
    LANE,
    LANE_CONNECTOR,
    ROADBLOCK,
    ROADBLOCK_CONNECTOR,
    WALKWAY,
    Area,
    Lane,
    MapLayers,
    Roadblock,
)
from drift.errors import CacheError, DriftError

# ---- layer names (navsim.md §2 "Layer names ↔ nuPlan semantic layers") ----------------------
LANES = "lanes_polygons"  # LANE
LANE_CONNECTORS = "lane_connectors"  # LANE_CONNECTOR attributes, baseline as geometry
CONNECTOR_POLYGONS = "gen_lane_connectors_scaled_width_polygons"  # LANE_CONNECTOR polygons
LANE_GROUPS = "lane_groups_polygons"  # ROADBLOCK
LANE_GROUP_CONNECTORS = "lane_group_connectors"  # ROADBLOCK_CONNECTOR
BASELINE_PATHS = "baseline_paths"  # BASELINE_PATHS, keyed by lane_fid or lane_connector_fid
META = "meta"  # key/value rows, projectedCoordSystem (navsim.md §2 "Storage")

# navsim.md §2: INTERSECTION, CARPARK_AREA, CROSSWALK, WALKWAYS layers
AREA_LAYERS: dict[str, str] = {
    "intersections": INTERSECTION,
    "carpark_areas": CARPARK_AREA,
    "crosswalks": CROSSWALK,
    "walkways": WALKWAY,
}
# navsim.md §2: STOP_LINE and the DRIVABLE_AREA parts (road_segments, generic_drivable_areas) and
# the lane boundaries are not used by the PDM scorer; the writer creates them empty
EMPTY_LAYERS: dict[str, str] = {
    "stop_polygons": "Polygon",
    "road_segments": "Polygon",
    "generic_drivable_areas": "Polygon",
    "boundaries": "LineString",
    "traffic_lights": "Point",  # map_api.py: NuPlanMapWrapper's one point layer
}
# columns nuPlan reads on an empty layer: nuplan_map.py::is_in_layer(TURN_STOP) selects on it
EMPTY_LAYER_COLUMNS: dict[str, tuple[str, ...]] = {"stop_polygons": ("stop_polygon_type_fid",)}
# The geometry type of every layer nuPlan reads, as in the real maps: nuplan-devkit
# nuplan/database/maps_db/map_api.py (NuPlanMapWrapper: vector_polygon_layers,
# vector_line_layers = lane_connectors and boundaries, vector_point_layers = traffic_lights);
# baseline_paths are linestrings and gen_lane_connectors_scaled_width_polygons polygons
# (nuplan_map/lane_connector.py: baseline_path.linestring, polygon = that row's geometry)
GEOMETRY_TYPES: dict[str, str] = {
    LANES: "Polygon",
    LANE_CONNECTORS: "LineString",
    CONNECTOR_POLYGONS: "Polygon",
    LANE_GROUPS: "Polygon",
    LANE_GROUP_CONNECTORS: "Polygon",
    BASELINE_PATHS: "LineString",
    **{name: "Polygon" for name in AREA_LAYERS},
    **EMPTY_LAYERS,
}
NUPLAN_LAYERS: tuple[str, ...] = (
    LANES,
    LANE_CONNECTORS,
    CONNECTOR_POLYGONS,
    LANE_GROUPS,
    LANE_GROUP_CONNECTORS,
    BASELINE_PATHS,
    *AREA_LAYERS,
    *EMPTY_LAYERS,
    META,
)
# what the reader needs; carpark_areas, crosswalks and walkways are optional
REQUIRED_LAYERS: tuple[str, ...] = (
    LANES,
    LANE_CONNECTORS,
    CONNECTOR_POLYGONS,
    LANE_GROUPS,
    LANE_GROUP_CONNECTORS,
    BASELINE_PATHS,
    "intersections",
    META,
)
# navsim.md §2: meta row whose value is the CRS every layer is reprojected to
PROJECTED_CRS_KEY = "projectedCoordSystem"
# our own meta rows (real nuPlan maps lack them)
FORMAT_KEY, CRS_KEY, OFFSET_KEY, NAME_KEY = (
    "drift_format",
    "drift_crs",
    "drift_origin_offset",
    "drift_name",
)
FORMAT_VERSION = "drift-planner nuplan-gpkg 1"
UTM_SCALE = Decimal("0.9996")  # UTM: transverse Mercator with k_0 = 0.9996
UTM_FALSE_EASTING = Decimal(500000)
UTM_FALSE_NORTHING_SOUTH = Decimal(10000000)
SQLITE_MAGIC = b"SQLite format 3\x00"  # navsim.md §2: a GPKG file is an SQLite GeoPackage

_PYOGRIO_ERRORS = (pyogrio.errors.DataSourceError, pyogrio.errors.DataLayerError, OSError)


# ---- CRS ------------------------------------------------------------------------------------
def _dec(value: float | str) -> Decimal:
    return Decimal(repr(float(value))) if not isinstance(value, str) else Decimal(value)


def _num(value: Decimal) -> str:
    text = format(value.normalize(), "f")
    return "0" if text in ("-0", "") else text


def local_crs(layers: MapLayers) -> str:
    """The projected CRS in which the map's local coordinates are correct, as a proj string.

    ``layers.crs`` + ``origin_offset`` (ox, oy) say: local (x, y) + (ox, oy) are coordinates in
    ``crs``. The same projection with false easting/northing lowered by (ox, oy) has the local
    coordinates themselves as its coordinates:

    - ``+proj=utm +zone=Z [+south] ...`` becomes ``+proj=tmerc +lat_0=0 +lon_0=<6Z - 183> +k=0.9996
      +x_0=<500000 - ox> +y_0=<-oy, +10000000 if south> ...`` (other tokens, e.g. ellps/datum, kept);
    - any other proj string gets ``+x_0``/``+y_0`` (default 0) lowered by (ox, oy);
    - a CRS in another notation (``EPSG:...``, WKT) is first turned into a proj string by pyproj;
    - an empty ``crs`` (or SUMO's ``"!"``, no projection) gives a local engineering CRS: a
      transverse Mercator with scale 1 at lat 0, lon 0 and false easting/northing (-ox, -oy), so
      that its coordinates are ours; its geographic meaning is arbitrary.

    The offsets are subtracted in decimal arithmetic on their shortest ``repr`` so that, e.g.,
    ox = 604099.6 gives ``+x_0=-104099.6`` exactly.
    """
    ox, oy = (_dec(v) for v in layers.origin_offset)
    crs = (layers.crs or "").strip()
    if crs in ("", "!"):  # SUMO writes projParameter="!" for "no projection"
        return (
            f"+proj=tmerc +lat_0=0 +lon_0=0 +k=1 +x_0={_num(-ox)} +y_0={_num(-oy)} "
            "+datum=WGS84 +units=m +no_defs"
        )
    if not crs.startswith("+"):
        try:
            crs = pyproj.CRS.from_user_input(crs).to_proj4()
        except ProjCRSError as exc:
            raise DriftError(
                f"map {layers.name}: crs {layers.crs!r} is not a CRS ({exc})"
            ) from None
    params: dict[str, str | None] = {}
    for token in crs.split():
        key, sep, value = token.lstrip("+").partition("=")
        params[key] = value if sep else None
    proj = params.get("proj")
    if proj in (None, "longlat", "latlong", "lonlat", "latlon", "geocent"):
        raise DriftError(
            f"map {layers.name}: crs {layers.crs!r} is not a projected CRS; cannot declare the "
            "local coordinates' CRS"
        )
    if proj == "utm":
        zone = params.pop("zone", None)
        south = "south" in params
        params.pop("south", None)
        if zone is None or not zone.isdigit():
            raise DriftError(f"map {layers.name}: UTM crs {layers.crs!r} has no +zone")
        head = {
            "proj": "tmerc",
            "lat_0": "0",
            "lon_0": str(6 * int(zone) - 183),  # central meridian of UTM zone Z
            "k": _num(UTM_SCALE),
            "x_0": _num(UTM_FALSE_EASTING),
            "y_0": _num(UTM_FALSE_NORTHING_SOUTH if south else Decimal(0)),
        }
        del params["proj"]
        params = {**head, **params}
    params["x_0"] = _num(_dec(params.get("x_0") or "0") - ox)
    params["y_0"] = _num(_dec(params.get("y_0") or "0") - oy)
    result = " ".join(f"+{k}" if v is None else f"+{k}={v}" for k, v in params.items())
    try:
        pyproj.CRS.from_user_input(result)
    except ProjCRSError as exc:
        raise DriftError(
            f"map {layers.name}: crs {layers.crs!r} gives no valid local CRS ({exc})"
        ) from None
    return result


# ---- writer ---------------------------------------------------------------------------------
def _fid(object_id: str, what: str, name: str) -> int:
    try:
        return int(object_id)
    except ValueError:
        raise DriftError(
            f"map {name}: {what} id {object_id!r} is not an integer; nuPlan fids are integers"
        ) from None


def _wkb_polygons(rings: Iterable[np.ndarray]) -> np.ndarray:
    """(P, 2) open rings → ISO WKB of Polygons (closing vertex appended; empty ring → empty)."""
    geoms = []
    for ring in rings:
        ring = np.asarray(ring, dtype=np.float64).reshape(-1, 2)
        if len(ring) == 0:
            geoms.append(shapely.Polygon())
        else:
            geoms.append(shapely.Polygon(np.concatenate([ring, ring[:1]])))
    return np.asarray(shapely.to_wkb(np.array(geoms, dtype=object), flavor="iso"), dtype=object)


def _wkb_lines(lines: Iterable[np.ndarray]) -> np.ndarray:
    geoms = [shapely.LineString(np.asarray(c, dtype=np.float64).reshape(-1, 2)) for c in lines]
    return np.asarray(shapely.to_wkb(np.array(geoms, dtype=object), flavor="iso"), dtype=object)


class _Table:
    """One layer to write: geometry (WKB or None) and columns (name → (values, null mask))."""

    def __init__(self, name: str, geometry_type: str | None, wkb: np.ndarray | None):
        self.name, self.geometry_type, self.wkb = name, geometry_type, wkb
        self.columns: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}

    def ints(self, column: str, values: list[int | None]) -> None:
        mask = np.array([v is None for v in values], dtype=bool)
        data = np.array([0 if v is None else v for v in values], dtype=np.int64)
        self.columns[column] = (data, mask if mask.any() else None)

    def floats(self, column: str, values: list[float]) -> None:
        self.columns[column] = (np.array(values, dtype=np.float64), None)  # NaN → null

    def strings(self, column: str, values: list[str]) -> None:
        self.columns[column] = (np.array(values, dtype=object), None)


def _tables(layers: MapLayers) -> list[_Table]:
    name = layers.name
    lanes = [lane for lane in layers.lanes.values() if lane.layer == LANE]
    connectors = [lane for lane in layers.lanes.values() if lane.layer == LANE_CONNECTOR]
    groups = [rb for rb in layers.roadblocks.values() if rb.layer == ROADBLOCK]
    group_connectors = [rb for rb in layers.roadblocks.values() if rb.layer == ROADBLOCK_CONNECTOR]
    for obj in [*layers.lanes.values(), *layers.roadblocks.values(), *layers.areas.values()]:
        if obj.layer not in (
            LANE,
            LANE_CONNECTOR,
            ROADBLOCK,
            ROADBLOCK_CONNECTOR,
            *AREA_LAYERS.values(),
        ):
            raise DriftError(f"map {name}: object {obj.id} has layer {obj.layer!r}, not exportable")

    def one(ids: list[str], what: str, obj_id: str) -> int | None:
        if len(ids) > 1:
            raise DriftError(
                f"map {name}: {what} {obj_id} has {len(ids)} {'/'.join(ids)}; nuPlan allows one"
            )
        return _fid(ids[0], what, name) if ids else None

    tables: list[_Table] = []
    # LANE: lanes_polygons (navsim.md §2). nuPlan numbers the lanes of a lane group from left to
    # right, lane_index 0 leftmost (nuplan_map/lane.py::adjacent_edges: left = lane_index - 1);
    # our roadblock lane_ids start with the rightmost lane, so lane_index = n - 1 - position.
    lane_index: dict[str, int] = {}
    for rb in groups:
        for k, lane_id in enumerate(rb.lane_ids):
            lane_index[lane_id] = len(rb.lane_ids) - 1 - k
    table = _Table(LANES, GEOMETRY_TYPES[LANES], _wkb_polygons(lane.polygon for lane in lanes))
    table.ints("fid", [_fid(lane.id, "lane", name) for lane in lanes])
    # nuplan_map.py::_get_lane looks a lane up by lane_fid (= its fid in the real maps)
    table.ints("lane_fid", [_fid(lane.id, "lane", name) for lane in lanes])
    table.ints("lane_group_fid", [_fid(lane.roadblock_id, "roadblock", name) for lane in lanes])
    table.ints("lane_index", [lane_index.get(lane.id) for lane in lanes])
    table.floats("speed_limit_mps", [lane.speed_limit_mps for lane in lanes])
    # boundaries are not exported (navsim.md §2: not used by the scorer): null fids
    table.ints("left_boundary_fid", [None] * len(lanes))
    table.ints("right_boundary_fid", [None] * len(lanes))
    table.floats("width", [lane.width for lane in lanes])  # extra column, not in nuPlan
    table.strings("name", [lane.name for lane in lanes])  # extra column, not in nuPlan
    tables.append(table)

    # LANE_CONNECTOR: lane_connectors (navsim.md §2): exit_lane_fid = incoming lane,
    # entry_lane_fid = outgoing lane; the geometry is the connector's baseline path, a linestring
    # as in the real maps (GEOMETRY_TYPES), so that nuPlan's proximity query finds it
    table = _Table(
        LANE_CONNECTORS,
        GEOMETRY_TYPES[LANE_CONNECTORS],
        _wkb_lines(c.centerline for c in connectors),
    )
    table.ints("fid", [_fid(c.id, "lane connector", name) for c in connectors])
    table.ints(
        "exit_lane_fid", [one(c.incoming, "lane connector incoming", c.id) for c in connectors]
    )
    table.ints(
        "entry_lane_fid", [one(c.outgoing, "lane connector outgoing", c.id) for c in connectors]
    )
    table.ints(
        "lane_group_connector_fid",
        [_fid(c.roadblock_id, "roadblock connector", name) for c in connectors],
    )
    table.floats("speed_limit_mps", [c.speed_limit_mps for c in connectors])
    # nuplan_map/lane_connector.py::has_traffic_lights / stop_lines: comma-separated stop-line
    # fids; no stop lines are exported (stop_polygons is empty)
    table.strings("traffic_light_stop_line_fids", [""] * len(connectors))
    table.floats("width", [c.width for c in connectors])  # extra column, not in nuPlan
    table.strings("name", [c.name for c in connectors])  # extra column, not in nuPlan
    tables.append(table)
    # navsim.md §2: connector polygons keyed by lane_connector_fid (own fid = the connector's)
    table = _Table(
        CONNECTOR_POLYGONS,
        GEOMETRY_TYPES[CONNECTOR_POLYGONS],
        _wkb_polygons(c.polygon for c in connectors),
    )
    table.ints("fid", [int(c.id) for c in connectors])
    table.ints("lane_connector_fid", [int(c.id) for c in connectors])
    tables.append(table)

    # ROADBLOCK: lane_groups_polygons; their lanes are found by lane_group_fid (navsim.md §2)
    table = _Table(
        LANE_GROUPS, GEOMETRY_TYPES[LANE_GROUPS], _wkb_polygons(rb.polygon for rb in groups)
    )
    table.ints("fid", [_fid(rb.id, "roadblock", name) for rb in groups])
    table.strings("name", [rb.name for rb in groups])  # extra column, not in nuPlan
    tables.append(table)

    # ROADBLOCK_CONNECTOR: lane_group_connectors (navsim.md §2). intersection_fid is the fid of
    # the INTERSECTION area; our intersection_id is that area's name (SUMO junction id)
    intersection_fid: dict[str, int] = {}
    for area in layers.areas.values():
        if area.layer == INTERSECTION:
            intersection_fid.setdefault(area.name, int(area.id))
    for area in layers.areas.values():
        if area.layer == INTERSECTION:
            intersection_fid.setdefault(area.id, int(area.id))
    table = _Table(
        LANE_GROUP_CONNECTORS,
        GEOMETRY_TYPES[LANE_GROUP_CONNECTORS],
        _wkb_polygons(rb.polygon for rb in group_connectors),
    )
    table.ints("fid", [_fid(rb.id, "roadblock connector", name) for rb in group_connectors])
    table.ints(
        "from_lane_group_fid",
        [one(rb.incoming, "roadblock connector incoming", rb.id) for rb in group_connectors],
    )
    table.ints(
        "to_lane_group_fid",
        [one(rb.outgoing, "roadblock connector outgoing", rb.id) for rb in group_connectors],
    )
    table.ints(
        "intersection_fid", [intersection_fid.get(rb.intersection_id) for rb in group_connectors]
    )
    table.strings("name", [rb.name for rb in group_connectors])  # extra column, not in nuPlan
    tables.append(table)

    # BASELINE_PATHS: one linestring per lane and per connector (navsim.md §2)
    paths = lanes + connectors
    table = _Table(
        BASELINE_PATHS,
        GEOMETRY_TYPES[BASELINE_PATHS],
        _wkb_lines(lane.centerline for lane in paths),
    )
    table.ints("fid", list(range(1, len(paths) + 1)))
    table.ints("lane_fid", [int(lane.id) if lane.layer == LANE else None for lane in paths])
    table.ints(
        "lane_connector_fid",
        [int(lane.id) if lane.layer == LANE_CONNECTOR else None for lane in paths],
    )
    tables.append(table)

    # INTERSECTION / CARPARK_AREA / CROSSWALK / WALKWAY polygons (navsim.md §2)
    for layer_name, layer in AREA_LAYERS.items():
        areas = layers.areas_of(layer)
        table = _Table(
            layer_name, GEOMETRY_TYPES[layer_name], _wkb_polygons(a.polygon for a in areas)
        )
        table.ints("fid", [_fid(a.id, "area", name) for a in areas])
        table.strings("name", [a.name for a in areas])  # extra column, not in nuPlan
        tables.append(table)
    for layer_name, geometry_type in EMPTY_LAYERS.items():
        table = _Table(layer_name, geometry_type, np.array([], dtype=object))
        table.ints("fid", [])
        for column in EMPTY_LAYER_COLUMNS.get(layer_name, ()):
            table.ints(column, [])
        tables.append(table)

    # meta: key/value rows; navsim.md §2: projectedCoordSystem is the CRS the reader projects to
    rows = {
        PROJECTED_CRS_KEY: local_crs(layers),
        FORMAT_KEY: FORMAT_VERSION,
        NAME_KEY: layers.name,
        CRS_KEY: layers.crs,
        OFFSET_KEY: " ".join(repr(float(v)) for v in layers.origin_offset),
    }
    table = _Table(META, None, None)
    table.strings("key", list(rows))
    table.strings("value", list(rows.values()))
    tables.append(table)
    return tables


def write_gpkg(layers: MapLayers, path: str | Path) -> None:
    """Write ``layers`` as a nuPlan-style GeoPackage at ``path``, atomically.

    Creates every layer of :data:`NUPLAN_LAYERS` (some empty). Geometries are written in the
    local coordinates of ``layers`` (float64, unchanged) under the CRS :func:`local_crs`.
    The file is written to a temp file in the same directory and renamed over ``path``
    (ARCHITECTURE.md contracts, as :mod:`drift.data.atomic`); on any error ``path`` is untouched.
    """
    path = Path(path)
    tables = _tables(layers)  # every validation error before touching the disk
    crs = local_crs(layers)
    path.parent.mkdir(parents=True, exist_ok=True)
    # GDAL's GPKG driver wants the .gpkg extension; the temp name keeps it
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}.gpkg")
    leftovers = [tmp, *(tmp.with_name(tmp.name + s) for s in ("-journal", "-wal", "-shm"))]
    for leftover in leftovers:
        leftover.unlink(missing_ok=True)
    # SQLite's per-commit syncs (one per layer) cost ~0.1 s each; the temp file is fsynced once
    # before the rename, which is what the atomic write needs. GDAL config is process-global:
    # restored afterwards (not thread-safe, as any GDAL config change)
    previous = pyogrio.get_gdal_config_option("OGR_SQLITE_SYNCHRONOUS")
    pyogrio.set_gdal_config_options({"OGR_SQLITE_SYNCHRONOUS": "OFF"})
    try:
        for table in tables:
            try:
                pyogrio.raw.write(
                    str(tmp),
                    table.wkb,
                    [values for values, _ in table.columns.values()],
                    list(table.columns),
                    field_mask=[mask for _, mask in table.columns.values()],
                    layer=table.name,
                    driver="GPKG",
                    geometry_type=table.geometry_type,
                    crs=crs if table.geometry_type else None,
                    promote_to_multi=False,
                )
            except (pyogrio.errors.DataSourceError, pyogrio.errors.DataLayerError) as exc:
                raise DriftError(
                    f"{path}: cannot write GeoPackage layer {table.name}: {_first_line(exc)}"
                ) from None
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        for leftover in leftovers:
            leftover.unlink(missing_ok=True)
        raise
    finally:
        pyogrio.set_gdal_config_options({"OGR_SQLITE_SYNCHRONOUS": previous})


# ---- reader ---------------------------------------------------------------------------------
def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _as_id(value: Any) -> str:
    """A fid-like cell (int, float with NaN for null, str, None) → decimal string, "" if null."""
    if value is None:
        return ""
    if isinstance(value, (float, np.floating)):
        if math.isnan(value):
            return ""
        return str(int(value)) if float(value).is_integer() else repr(float(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    text = str(value).strip()
    try:
        number = float(text)
    except ValueError:
        return text
    return str(int(number)) if number.is_integer() else text


def _as_float(value: Any) -> float:
    if value is None:
        return math.nan  # speed_limit_mps may be null in real data
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


class _Layer:
    """One layer as read: fids, shapely geometries (reprojected) or None, and columns."""

    def __init__(self, fids: np.ndarray, geoms: np.ndarray | None, columns: dict[str, np.ndarray]):
        self.fids, self.geoms, self.columns = fids, geoms, columns

    def column(self, name: str, path: Path, layer: str) -> np.ndarray:
        if name not in self.columns:
            raise CacheError(f"{path}: layer {layer}: no column {name!r}; not a nuPlan map")
        return self.columns[name]

    def ids(self) -> list[str]:
        return [_as_id(f) for f in self.fids]  # navsim.md §2: fid cast to str is the object id


class _Reader:
    def __init__(self, path: Path):
        self.path = path
        self.transformers: dict[str, pyproj.Transformer | None] = {}
        self.target: pyproj.CRS | None = None

    def fail(self, message: str, layer: str | None = None) -> CacheError:
        where = f"{self.path}: layer {layer}: " if layer else f"{self.path}: "
        return CacheError(where + message)

    def raw(self, layer: str, geometry: bool = True) -> tuple[dict, np.ndarray, Any, list]:
        try:
            meta, fids, wkb, data = pyogrio.raw.read(
                str(self.path), layer=layer, read_geometry=geometry, return_fids=True
            )
        except _PYOGRIO_ERRORS as exc:
            raise self.fail(
                f"cannot read ({_first_line(exc)}); truncated or not a GeoPackage", layer
            ) from None
        return meta, fids, wkb, data

    def read(self, layer: str, geometry: bool = True) -> _Layer:
        meta, fids, wkb, data = self.raw(layer, geometry)
        columns = {str(n): np.asarray(v) for n, v in zip(meta["fields"], data, strict=True)}
        geoms = None
        if geometry:
            if wkb is None:
                raise self.fail("has no geometry column", layer)
            try:
                geoms = shapely.from_wkb(np.asarray(wkb, dtype=object))
            except shapely.errors.GEOSException as exc:
                raise self.fail(f"corrupt geometry ({_first_line(exc)})", layer) from None
            geoms = self.reproject(geoms, meta.get("crs"), layer)
        return _Layer(np.asarray(fids, dtype=np.int64), geoms, columns)

    def reproject(self, geoms: np.ndarray, source: str | None, layer: str) -> np.ndarray:
        """navsim.md §2: every layer is reprojected from its own CRS to projectedCoordSystem.

        The source is the layer's own CRS, i.e. its srs_id in gpkg_geometry_columns, as
        navsim.md §2 asks of a faithful reader. A layer without CRS is taken to be in
        projectedCoordSystem already. Equal CRSs skip the
        transform, so maps written by :func:`write_gpkg` come back bit-exactly.
        """
        if source is None or self.target is None:
            return geoms
        if source not in self.transformers:
            try:
                src = pyproj.CRS.from_user_input(source)
            except ProjCRSError as exc:
                raise self.fail(f"unknown CRS ({_first_line(exc)})", layer) from None
            self.transformers[source] = (
                None
                if src == self.target
                else pyproj.Transformer.from_crs(src, self.target, always_xy=True)
            )
        transformer = self.transformers[source]
        if transformer is None:
            return geoms

        def apply(xy: np.ndarray) -> np.ndarray:
            x, y = transformer.transform(xy[:, 0], xy[:, 1])
            return np.column_stack([x, y])

        out = shapely.transform(geoms, apply)
        coords = shapely.get_coordinates(out)
        if len(coords) and not np.isfinite(coords).all():
            raise self.fail("coordinates cannot be projected to projectedCoordSystem", layer)
        return out

    def ring(self, geom: Any, layer: str, fid: str) -> np.ndarray:
        """Polygon → exterior ring (P, 2) float64 without the closing vertex."""
        if geom is None or shapely.is_empty(geom):
            return np.zeros((0, 2), dtype=np.float64)
        kind = shapely.get_type_id(geom)
        if kind in (6, 7):  # MultiPolygon / GeometryCollection (real data): keep the largest part
            parts = [p for p in shapely.get_parts(geom) if shapely.get_type_id(p) == 3]
            if not parts:
                raise self.fail(f"object {fid} is not a polygon", layer)
            geom = max(parts, key=lambda p: p.area)
        elif kind != 3:
            raise self.fail(f"object {fid} is a {geom.geom_type}, not a polygon", layer)
        # MapLayers keeps exterior rings only: holes (real data) are dropped
        coords = shapely.get_coordinates(shapely.get_exterior_ring(geom))
        if len(coords) > 1 and np.array_equal(coords[0], coords[-1]):
            coords = coords[:-1]
        return np.ascontiguousarray(coords, dtype=np.float64)

    def line(self, geom: Any, layer: str, fid: str) -> np.ndarray:
        """LineString → vertices (C, 2) float64 in driving direction."""
        if geom is None or shapely.is_empty(geom):
            raise self.fail(f"baseline path {fid} is empty", layer)
        kind = shapely.get_type_id(geom)
        if kind == 5:  # MultiLineString (real data): keep the longest part
            geom = max(shapely.get_parts(geom), key=lambda p: p.length)
        elif kind not in (1, 2):
            raise self.fail(f"baseline path {fid} is a {geom.geom_type}, not a linestring", layer)
        return np.ascontiguousarray(shapely.get_coordinates(geom), dtype=np.float64)


def _names(table: _Layer, ids: list[str]) -> list[str]:
    """The extra ``name`` column when written by us, else the fid string (nuPlan has no names)."""
    if "name" not in table.columns:
        return list(ids)
    return [
        str(n) if n is not None and str(n) != "" else object_id
        for n, object_id in zip(table.columns["name"], ids, strict=True)
    ]


def _by_fid(ids: Iterable[str]) -> list[str]:
    return sorted(ids, key=_sort_key)


def _sort_key(object_id: str) -> tuple[int, int | str]:
    try:
        return (0, int(object_id))
    except ValueError:
        return (1, object_id)


def read_gpkg(path: str | Path, name: str) -> MapLayers:
    """Read a nuPlan-style GeoPackage map (ours or nuPlan's) as :class:`MapLayers` ``name``.

    Every layer is reprojected from its own CRS to ``meta``'s ``projectedCoordSystem``
    (navsim.md §2). Objects are keyed by ``str(fid)``; ``lanes`` (LANEs and LANE_CONNECTORs),
    ``roadblocks`` and ``areas`` are each in ascending integer fid order. Polygons are exterior
    rings (P, 2) float64 without closing vertex; centerlines (C, 2) float64.
    Any problem with the file raises :class:`CacheError` in one line naming the file and layer.
    """
    path = Path(path)
    if not path.is_file():
        raise CacheError(f"{path}: map file not found")
    try:
        with open(path, "rb") as handle:
            magic = handle.read(len(SQLITE_MAGIC))
    except OSError as exc:
        raise CacheError(f"{path}: cannot read map file ({exc.strerror})") from None
    if magic != SQLITE_MAGIC:  # navsim.md §2: a GPKG file is an SQLite GeoPackage
        raise CacheError(f"{path}: not a GeoPackage (no SQLite header)")
    reader = _Reader(path)
    try:
        present = {str(row[0]) for row in pyogrio.list_layers(str(path))}
    except _PYOGRIO_ERRORS as exc:
        raise CacheError(f"{path}: not a readable GeoPackage ({_first_line(exc)})") from None
    missing = [layer for layer in REQUIRED_LAYERS if layer not in present]
    if missing:
        raise CacheError(
            f"{path}: layer {missing[0]} missing; not a nuPlan map (required: {', '.join(missing)})"
        )

    # meta: projectedCoordSystem (navsim.md §2 gpkg_mapsdb.py::load_vector_layer)
    meta = reader.read(META, geometry=False)
    keys = [str(k) for k in meta.column("key", path, META)]
    values = [None if v is None else str(v) for v in meta.column("value", path, META)]
    meta_rows = dict(zip(keys, values, strict=True))
    target = meta_rows.get(PROJECTED_CRS_KEY)
    if not target:
        raise reader.fail(f"no {PROJECTED_CRS_KEY} row", META)
    try:
        reader.target = pyproj.CRS.from_user_input(target)
    except ProjCRSError as exc:
        raise reader.fail(
            f"{PROJECTED_CRS_KEY} {target!r} is not a CRS ({_first_line(exc)})", META
        ) from None

    lanes_t = reader.read(LANES)
    connectors_t = reader.read(LANE_CONNECTORS, geometry=False)
    cpoly_t = reader.read(CONNECTOR_POLYGONS)
    groups_t = reader.read(LANE_GROUPS)
    gconn_t = reader.read(LANE_GROUP_CONNECTORS)
    paths_t = reader.read(BASELINE_PATHS)
    area_tables = {
        layer_name: reader.read(layer_name) for layer_name in AREA_LAYERS if layer_name in present
    }

    # baseline paths keyed by lane_fid / lane_connector_fid (navsim.md §2)
    lane_path: dict[str, int] = {}
    connector_path: dict[str, int] = {}
    lane_fid_col = paths_t.column("lane_fid", path, BASELINE_PATHS)
    connector_fid_col = paths_t.column("lane_connector_fid", path, BASELINE_PATHS)
    for row, (lf, cf) in enumerate(zip(lane_fid_col, connector_fid_col, strict=True)):
        if (lane_id := _as_id(lf)) != "":
            lane_path.setdefault(lane_id, row)
        if (connector_id := _as_id(cf)) != "":
            connector_path.setdefault(connector_id, row)
    path_fids = paths_t.ids()

    def centerline(object_id: str, table: dict[str, int], layer: str) -> np.ndarray:
        row = table.get(object_id)
        if row is None:
            raise reader.fail(f"{layer} {object_id} has no baseline path", BASELINE_PATHS)
        return reader.line(paths_t.geoms[row], BASELINE_PATHS, path_fids[row])

    def widths(table: _Layer, polygons: list[np.ndarray], lines: list[np.ndarray]) -> list[float]:
        """Explicit ``width`` column (ours), else polygon area / centerline length (nuPlan)."""
        explicit = table.columns.get("width")
        out = []
        for k, (poly, line) in enumerate(zip(polygons, lines, strict=True)):
            value = _as_float(explicit[k]) if explicit is not None else math.nan
            if not math.isfinite(value):
                length = float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())
                area = float(shapely.Polygon(poly).area) if len(poly) >= 3 else 0.0
                value = area / length if length > 0 else 0.0
            out.append(value)
        return out

    # ---- LANE (lanes_polygons) -------------------------------------------------------------
    lane_ids = lanes_t.ids()
    lane_group = [_as_id(v) for v in lanes_t.column("lane_group_fid", path, LANES)]
    lane_index = [_as_float(v) for v in lanes_t.column("lane_index", path, LANES)]
    lane_speed = [_as_float(v) for v in lanes_t.column("speed_limit_mps", path, LANES)]
    lane_polys = [reader.ring(g, LANES, i) for g, i in zip(lanes_t.geoms, lane_ids, strict=True)]
    lane_lines = [centerline(i, lane_path, "lane") for i in lane_ids]
    lane_widths = widths(lanes_t, lane_polys, lane_lines)
    lane_names = _names(lanes_t, lane_ids)

    # ---- LANE_CONNECTOR (lane_connectors + gen_lane_connectors_scaled_width_polygons) -------
    conn_ids = connectors_t.ids()
    exit_lane = [_as_id(v) for v in connectors_t.column("exit_lane_fid", path, LANE_CONNECTORS)]
    entry_lane = [_as_id(v) for v in connectors_t.column("entry_lane_fid", path, LANE_CONNECTORS)]
    conn_group = [
        _as_id(v) for v in connectors_t.column("lane_group_connector_fid", path, LANE_CONNECTORS)
    ]
    conn_speed = [
        _as_float(v) for v in connectors_t.column("speed_limit_mps", path, LANE_CONNECTORS)
    ]
    cpoly_row: dict[str, int] = {}
    for row, v in enumerate(cpoly_t.column("lane_connector_fid", path, CONNECTOR_POLYGONS)):
        cpoly_row.setdefault(_as_id(v), row)
    cpoly_fids = cpoly_t.ids()
    conn_polys = []
    for connector_id in conn_ids:
        row = cpoly_row.get(connector_id)
        if row is None:
            raise reader.fail(f"lane connector {connector_id} has no polygon", CONNECTOR_POLYGONS)
        conn_polys.append(reader.ring(cpoly_t.geoms[row], CONNECTOR_POLYGONS, cpoly_fids[row]))
    conn_lines = [centerline(i, connector_path, "lane connector") for i in conn_ids]
    conn_widths = widths(connectors_t, conn_polys, conn_lines)
    conn_names = _names(connectors_t, conn_ids)

    # ---- graph (navsim.md §2 "Graph semantics"): a lane's incoming edges are the connectors
    # whose entry_lane_fid is the lane, its outgoing the connectors whose exit_lane_fid is it
    lane_in: dict[str, list[str]] = {i: [] for i in lane_ids}
    lane_out: dict[str, list[str]] = {i: [] for i in lane_ids}
    for connector_id, src, dst in zip(conn_ids, exit_lane, entry_lane, strict=True):
        if dst in lane_in:
            lane_in[dst].append(connector_id)
        if src in lane_out:
            lane_out[src].append(connector_id)

    # lanes of a lane group: nuPlan numbers them left to right, lane_index 0 leftmost, and the
    # left neighbour is lane_index - 1 (nuplan_map/lane.py::adjacent_edges); our lane_ids start
    # with the rightmost lane, whose left neighbour is the next one
    group_lanes: dict[str, list[int]] = {}
    for row, group in enumerate(lane_group):
        group_lanes.setdefault(group, []).append(row)
    left: dict[str, str] = {}
    right: dict[str, str] = {}
    for rows in group_lanes.values():
        by_index = {}
        for row in rows:
            if math.isfinite(lane_index[row]):
                by_index.setdefault(int(lane_index[row]), lane_ids[row])
        for row in rows:
            if math.isfinite(lane_index[row]):
                k = int(lane_index[row])
                left[lane_ids[row]] = by_index.get(k - 1, "")
                right[lane_ids[row]] = by_index.get(k + 1, "")

    lanes: dict[str, Lane] = {}
    for k, lane_id in enumerate(lane_ids):
        lanes[lane_id] = Lane(
            id=lane_id,
            name=lane_names[k],
            layer=LANE,
            roadblock_id=lane_group[k],
            polygon=lane_polys[k],
            centerline=lane_lines[k],
            speed_limit_mps=lane_speed[k],
            width=lane_widths[k],
            incoming=_by_fid(lane_in[lane_id]),
            outgoing=_by_fid(lane_out[lane_id]),
            left_neighbor=left.get(lane_id, ""),
            right_neighbor=right.get(lane_id, ""),
        )
    for k, connector_id in enumerate(conn_ids):
        if connector_id in lanes:
            raise reader.fail(
                f"fid {connector_id} is both a lane and a lane connector", LANE_CONNECTORS
            )
        lanes[connector_id] = Lane(
            id=connector_id,
            name=conn_names[k],
            layer=LANE_CONNECTOR,
            roadblock_id=conn_group[k],
            polygon=conn_polys[k],
            centerline=conn_lines[k],
            speed_limit_mps=conn_speed[k],
            width=conn_widths[k],
            incoming=[exit_lane[k]] if exit_lane[k] else [],  # exit_lane_fid = incoming lane
            outgoing=[entry_lane[k]] if entry_lane[k] else [],  # entry_lane_fid = outgoing lane
        )
    lanes = {i: lanes[i] for i in _by_fid(lanes)}

    # ---- areas (intersections, carpark_areas, crosswalks, walkways) --------------------------
    areas: dict[str, Area] = {}
    for layer_name, table in area_tables.items():
        ids = table.ids()
        for object_id, area_name, geom in zip(ids, _names(table, ids), table.geoms, strict=True):
            if object_id in areas:
                raise reader.fail(f"fid {object_id} is in two area layers", layer_name)
            polygon = reader.ring(geom, layer_name, object_id)
            areas[object_id] = Area(object_id, area_name, AREA_LAYERS[layer_name], polygon)
    areas = {i: areas[i] for i in _by_fid(areas)}

    # ---- ROADBLOCK (lane_groups_polygons) and ROADBLOCK_CONNECTOR (lane_group_connectors) ----
    gconn_ids = gconn_t.ids()
    from_group = [
        _as_id(v) for v in gconn_t.column("from_lane_group_fid", path, LANE_GROUP_CONNECTORS)
    ]
    to_group = [_as_id(v) for v in gconn_t.column("to_lane_group_fid", path, LANE_GROUP_CONNECTORS)]
    junction = [_as_id(v) for v in gconn_t.column("intersection_fid", path, LANE_GROUP_CONNECTORS)]
    group_in: dict[str, list[str]] = {}
    group_out: dict[str, list[str]] = {}
    for connector_id, src, dst in zip(gconn_ids, from_group, to_group, strict=True):
        group_out.setdefault(src, []).append(connector_id)
        group_in.setdefault(dst, []).append(connector_id)
    conn_of_group: dict[str, list[str]] = {}
    for connector_id, group in zip(conn_ids, conn_group, strict=True):
        conn_of_group.setdefault(group, []).append(connector_id)

    roadblocks: dict[str, Roadblock] = {}
    group_ids = groups_t.ids()
    for object_id, rb_name, geom in zip(
        group_ids, _names(groups_t, group_ids), groups_t.geoms, strict=True
    ):
        rows = group_lanes.get(object_id, [])
        # rightmost first = descending nuPlan lane_index (null indices last, then by fid)
        rows = sorted(
            rows,
            key=lambda r: (
                -lane_index[r] if math.isfinite(lane_index[r]) else math.inf,
                _sort_key(lane_ids[r]),
            ),
        )
        roadblocks[object_id] = Roadblock(
            id=object_id,
            name=rb_name,
            layer=ROADBLOCK,
            polygon=reader.ring(geom, LANE_GROUPS, object_id),
            lane_ids=[lane_ids[r] for r in rows],
            incoming=_by_fid(group_in.get(object_id, [])),
            outgoing=_by_fid(group_out.get(object_id, [])),
        )
    for k, (object_id, rb_name, geom) in enumerate(
        zip(gconn_ids, _names(gconn_t, gconn_ids), gconn_t.geoms, strict=True)
    ):
        if object_id in roadblocks:
            raise reader.fail(
                f"fid {object_id} is both a lane group and a connector", LANE_GROUP_CONNECTORS
            )
        # intersection_id: the intersection's name (ours: SUMO junction id; nuPlan: its fid)
        area = areas.get(junction[k])
        roadblocks[object_id] = Roadblock(
            id=object_id,
            name=rb_name,
            layer=ROADBLOCK_CONNECTOR,
            polygon=reader.ring(geom, LANE_GROUP_CONNECTORS, object_id),
            lane_ids=_by_fid(conn_of_group.get(object_id, [])),
            incoming=[from_group[k]] if from_group[k] else [],
            outgoing=[to_group[k]] if to_group[k] else [],
            intersection_id=area.name
            if area is not None and area.layer == INTERSECTION
            else junction[k],
        )
    roadblocks = {i: roadblocks[i] for i in _by_fid(roadblocks)}

    # crs / origin_offset: ours recorded in drift_* rows when they still describe the file's
    # projectedCoordSystem; a real nuPlan map is in projectedCoordSystem itself, offset (0, 0)
    crs, offset = target, (0.0, 0.0)
    if (
        meta_rows.get(FORMAT_KEY) == FORMAT_VERSION
        and CRS_KEY in meta_rows
        and OFFSET_KEY in meta_rows
    ):
        try:
            ox, oy = (float(v) for v in (meta_rows[OFFSET_KEY] or "").split())
            original = MapLayers(name, {}, {}, {}, meta_rows[CRS_KEY] or "", (ox, oy))
            if local_crs(original) == target:
                crs, offset = original.crs, original.origin_offset
        except (ValueError, DriftError):
            pass  # rows edited by hand: keep nuPlan's reading
    return MapLayers(name, lanes, roadblocks, areas, crs, offset)


__all__: tuple[str, ...] = (
    "GEOMETRY_TYPES",
    "NUPLAN_LAYERS",
    "REQUIRED_LAYERS",
    "local_crs",
    "read_gpkg",
    "write_gpkg",
)
