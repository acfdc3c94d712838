"""nuPlan-style GeoPackage maps (navsim.md §2) for :class:`drift.data.map.MapLayers`.

:func:`~drift.data.navsim.gpkg_writer.write_gpkg` exports a map in nuPlan's GPKG layout (layer and column names of navsim.md §2);
:func:`~drift.data.navsim.gpkg_reader.read_gpkg` reads such a file back, and also reads the real nuPlan maps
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

Modules: this one holds the format (layer names, geometry types, meta keys) and the CRS rule
(:func:`local_crs`); ``gpkg_writer`` writes (``write_gpkg``), ``gpkg_reader`` reads
(``read_gpkg``).
"""

from __future__ import annotations

from decimal import Decimal

import pyproj
from pyproj.exceptions import CRSError as ProjCRSError

from drift.data.map import (
    CARPARK_AREA,
    CROSSWALK,
    INTERSECTION,
    WALKWAY,
    MapLayers,
)
from drift.errors import DriftError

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


def first_line(exc: BaseException) -> str:
    """The first line of an error's text (GDAL and GEOS messages run to several lines)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
