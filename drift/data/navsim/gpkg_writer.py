"""Writing a map as a nuPlan-style GeoPackage (``write_gpkg``): one table per layer of
:data:`drift.data.navsim.gpkg.NUPLAN_LAYERS`, with nuPlan's column names (navsim.md §2); the
format, the CRS rule and the reader's fallbacks are in ``drift.data.navsim.gpkg``'s docstring.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pyogrio
import pyogrio.errors
import pyogrio.raw
import shapely

from drift.data.map import (
    INTERSECTION,
    LANE,
    LANE_CONNECTOR,
    ROADBLOCK,
    ROADBLOCK_CONNECTOR,
    Lane,
    MapLayers,
    Roadblock,
)
from drift.data.navsim.gpkg import (
    AREA_LAYERS,
    BASELINE_PATHS,
    CONNECTOR_POLYGONS,
    CRS_KEY,
    EMPTY_LAYER_COLUMNS,
    EMPTY_LAYERS,
    FORMAT_KEY,
    FORMAT_VERSION,
    GEOMETRY_TYPES,
    LANE_CONNECTORS,
    LANE_GROUP_CONNECTORS,
    LANE_GROUPS,
    LANES,
    META,
    NAME_KEY,
    OFFSET_KEY,
    PROJECTED_CRS_KEY,
    first_line,
    local_crs,
)
from drift.errors import DriftError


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


def _one(ids: list[str], what: str, obj_id: str, name: str) -> int | None:
    if len(ids) > 1:
        raise DriftError(
            f"map {name}: {what} {obj_id} has {len(ids)} {'/'.join(ids)}; nuPlan allows one"
        )
    return _fid(ids[0], what, name) if ids else None


def _tables(layers: MapLayers) -> list[_Table]:
    """Every table to write, in file order; any object nuPlan cannot hold fails here, before
    the disk is touched."""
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
    return [
        _lane_table(name, lanes, groups),
        *_connector_tables(name, connectors),
        _group_table(name, groups),
        _group_connector_table(layers, group_connectors),
        _baseline_table(lanes, connectors),
        *_area_tables(layers),
        _meta_table(layers),
    ]


def _lane_table(name: str, lanes: list[Lane], groups: list[Roadblock]) -> _Table:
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
    return table


def _connector_tables(name: str, connectors: list[Lane]) -> list[_Table]:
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
        "exit_lane_fid",
        [_one(c.incoming, "lane connector incoming", c.id, name) for c in connectors],
    )
    table.ints(
        "entry_lane_fid",
        [_one(c.outgoing, "lane connector outgoing", c.id, name) for c in connectors],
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
    first = table
    # navsim.md §2: connector polygons keyed by lane_connector_fid (own fid = the connector's)
    table = _Table(
        CONNECTOR_POLYGONS,
        GEOMETRY_TYPES[CONNECTOR_POLYGONS],
        _wkb_polygons(c.polygon for c in connectors),
    )
    table.ints("fid", [int(c.id) for c in connectors])
    table.ints("lane_connector_fid", [int(c.id) for c in connectors])
    return [first, table]


def _group_table(name: str, groups: list[Roadblock]) -> _Table:
    # ROADBLOCK: lane_groups_polygons; their lanes are found by lane_group_fid (navsim.md §2)
    table = _Table(
        LANE_GROUPS, GEOMETRY_TYPES[LANE_GROUPS], _wkb_polygons(rb.polygon for rb in groups)
    )
    table.ints("fid", [_fid(rb.id, "roadblock", name) for rb in groups])
    table.strings("name", [rb.name for rb in groups])  # extra column, not in nuPlan
    return table


def _group_connector_table(layers: MapLayers, group_connectors: list[Roadblock]) -> _Table:
    name = layers.name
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
        [_one(rb.incoming, "roadblock connector incoming", rb.id, name) for rb in group_connectors],
    )
    table.ints(
        "to_lane_group_fid",
        [_one(rb.outgoing, "roadblock connector outgoing", rb.id, name) for rb in group_connectors],
    )
    table.ints(
        "intersection_fid", [intersection_fid.get(rb.intersection_id) for rb in group_connectors]
    )
    table.strings("name", [rb.name for rb in group_connectors])  # extra column, not in nuPlan
    return table


def _baseline_table(lanes: list[Lane], connectors: list[Lane]) -> _Table:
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
    return table


def _area_tables(layers: MapLayers) -> list[_Table]:
    name = layers.name
    # INTERSECTION / CARPARK_AREA / CROSSWALK / WALKWAY polygons (navsim.md §2)
    tables = []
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
    return tables


def _meta_table(layers: MapLayers) -> _Table:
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
    return table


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
                    f"{path}: cannot write GeoPackage layer {table.name}: {first_line(exc)}"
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
