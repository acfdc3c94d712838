"""Reading a nuPlan-style GeoPackage map (``read_gpkg``): ours (drift.data.navsim.gpkg_writer)
or nuPlan's real ``maps/<location>/<version>/map.gpkg``, interpreted as
``nuplan/database/maps_db/gpkg_mapsdb.py`` and ``nuplan/common/maps/nuplan_map/*.py`` do; the
format and the fallbacks for real maps are in ``drift.data.navsim.gpkg``'s docstring.

Over 400 lines because it is one reader of one format, read top to bottom: cell and layer access
(``_Reader``: reprojection, rings, lines), then one function per nuPlan layer family (lanes,
connectors, areas, roadblocks), then the CRS; the parts share the private ``_Reader`` / ``_Rows``
types and are of no use alone.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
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
    INTERSECTION,
    LANE,
    LANE_CONNECTOR,
    ROADBLOCK,
    ROADBLOCK_CONNECTOR,
    Area,
    Lane,
    MapLayers,
    Roadblock,
)
from drift.data.navsim.gpkg import (
    AREA_LAYERS,
    BASELINE_PATHS,
    CONNECTOR_POLYGONS,
    CRS_KEY,
    FORMAT_KEY,
    FORMAT_VERSION,
    LANE_CONNECTORS,
    LANE_GROUP_CONNECTORS,
    LANE_GROUPS,
    LANES,
    META,
    OFFSET_KEY,
    PROJECTED_CRS_KEY,
    REQUIRED_LAYERS,
    SQLITE_MAGIC,
    first_line,
    local_crs,
)
from drift.errors import CacheError, DriftError

_PYOGRIO_ERRORS = (pyogrio.errors.DataSourceError, pyogrio.errors.DataLayerError, OSError)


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
                f"cannot read ({first_line(exc)}); truncated or not a GeoPackage", layer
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
                raise self.fail(f"corrupt geometry ({first_line(exc)})", layer) from None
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
                raise self.fail(f"unknown CRS ({first_line(exc)})", layer) from None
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
    reader, present = _open(path)
    meta_rows, target = _read_meta(reader, path)
    lanes_t = reader.read(LANES)
    connectors_t = reader.read(LANE_CONNECTORS, geometry=False)
    cpoly_t = reader.read(CONNECTOR_POLYGONS)
    groups_t = reader.read(LANE_GROUPS)
    gconn_t = reader.read(LANE_GROUP_CONNECTORS)
    paths_t = reader.read(BASELINE_PATHS)
    area_tables = {
        layer_name: reader.read(layer_name) for layer_name in AREA_LAYERS if layer_name in present
    }
    paths = _BaselinePaths(reader, paths_t, path)
    lane_rows = _lane_rows(reader, path, lanes_t, paths)
    conn_rows = _connector_rows(reader, path, connectors_t, cpoly_t, paths)
    lanes = _lanes(reader, lane_rows, conn_rows)
    areas = _areas(reader, area_tables)
    roadblocks = _roadblocks(reader, path, groups_t, gconn_t, lane_rows, conn_rows, areas)
    crs, offset = _crs_and_offset(meta_rows, target, name)
    return MapLayers(name, lanes, roadblocks, areas, crs, offset)


def _open(path: Path) -> tuple[_Reader, set[str]]:
    """A reader of a file that is a GeoPackage with every required layer, and its layers."""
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
        raise CacheError(f"{path}: not a readable GeoPackage ({first_line(exc)})") from None
    missing = [layer for layer in REQUIRED_LAYERS if layer not in present]
    if missing:
        raise CacheError(
            f"{path}: layer {missing[0]} missing; not a nuPlan map (required: {', '.join(missing)})"
        )
    return reader, present


def _read_meta(reader: _Reader, path: Path) -> tuple[dict[str, str | None], str]:
    """``meta``'s rows, and its projectedCoordSystem, set as the reader's target CRS."""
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
            f"{PROJECTED_CRS_KEY} {target!r} is not a CRS ({first_line(exc)})", META
        ) from None
    return meta_rows, target


class _BaselinePaths:
    """Baseline paths keyed by lane_fid / lane_connector_fid (navsim.md §2)."""

    def __init__(self, reader: _Reader, table: _Layer, path: Path) -> None:
        self.reader, self.table = reader, table
        self.rows: dict[str, dict[str, int]] = {"lane": {}, "lane connector": {}}
        lane_fid_col = table.column("lane_fid", path, BASELINE_PATHS)
        connector_fid_col = table.column("lane_connector_fid", path, BASELINE_PATHS)
        for row, (lf, cf) in enumerate(zip(lane_fid_col, connector_fid_col, strict=True)):
            if (lane_id := _as_id(lf)) != "":
                self.rows["lane"].setdefault(lane_id, row)
            if (connector_id := _as_id(cf)) != "":
                self.rows["lane connector"].setdefault(connector_id, row)
        self.fids = table.ids()

    def centerline(self, object_id: str, kind: str) -> np.ndarray:
        """The baseline of lane (``kind`` "lane") or connector ("lane connector") ``object_id``."""
        row = self.rows[kind].get(object_id)
        if row is None:
            raise self.reader.fail(f"{kind} {object_id} has no baseline path", BASELINE_PATHS)
        return self.reader.line(self.table.geoms[row], BASELINE_PATHS, self.fids[row])


def _widths(table: _Layer, polygons: list[np.ndarray], lines: list[np.ndarray]) -> list[float]:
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


@dataclass
class _Rows:
    """The columns of the lanes (or lane connectors) as read, row by row."""

    ids: list[str]
    group: list[str]  # lane_group_fid (lanes) / lane_group_connector_fid (connectors)
    speed: list[float]
    polys: list[np.ndarray]
    lines: list[np.ndarray]
    widths: list[float]
    names: list[str]
    lane_index: list[float] | None = None  # lanes: nuPlan lane_index, 0 leftmost
    exit_lane: list[str] | None = None  # connectors: exit_lane_fid = incoming lane
    entry_lane: list[str] | None = None  # connectors: entry_lane_fid = outgoing lane


def _lane_rows(reader: _Reader, path: Path, lanes_t: _Layer, paths: _BaselinePaths) -> _Rows:
    """LANE (lanes_polygons)."""
    lane_ids = lanes_t.ids()
    lane_group = [_as_id(v) for v in lanes_t.column("lane_group_fid", path, LANES)]
    lane_index = [_as_float(v) for v in lanes_t.column("lane_index", path, LANES)]
    lane_speed = [_as_float(v) for v in lanes_t.column("speed_limit_mps", path, LANES)]
    lane_polys = [reader.ring(g, LANES, i) for g, i in zip(lanes_t.geoms, lane_ids, strict=True)]
    lane_lines = [paths.centerline(i, "lane") for i in lane_ids]
    return _Rows(
        ids=lane_ids,
        group=lane_group,
        lane_index=lane_index,
        speed=lane_speed,
        polys=lane_polys,
        lines=lane_lines,
        widths=_widths(lanes_t, lane_polys, lane_lines),
        names=_names(lanes_t, lane_ids),
    )


def _connector_rows(
    reader: _Reader, path: Path, connectors_t: _Layer, cpoly_t: _Layer, paths: _BaselinePaths
) -> _Rows:
    """LANE_CONNECTOR (lane_connectors + gen_lane_connectors_scaled_width_polygons)."""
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
    conn_lines = [paths.centerline(i, "lane connector") for i in conn_ids]
    return _Rows(
        ids=conn_ids,
        group=conn_group,
        speed=conn_speed,
        polys=conn_polys,
        lines=conn_lines,
        widths=_widths(connectors_t, conn_polys, conn_lines),
        names=_names(connectors_t, conn_ids),
        exit_lane=exit_lane,
        entry_lane=entry_lane,
    )


def _group_lanes(lanes: _Rows) -> dict[str, list[int]]:
    """Rows of the lanes of each lane group."""
    group_lanes: dict[str, list[int]] = {}
    for row, group in enumerate(lanes.group):
        group_lanes.setdefault(group, []).append(row)
    return group_lanes


def _neighbours(lanes: _Rows) -> tuple[dict[str, str], dict[str, str]]:
    """Left and right neighbour of each lane. nuPlan numbers the lanes of a lane group left to
    right, lane_index 0 leftmost, and the left neighbour is lane_index - 1
    (nuplan_map/lane.py::adjacent_edges); our lane_ids start with the rightmost lane, whose left
    neighbour is the next one."""
    assert lanes.lane_index is not None
    lane_index, lane_ids = lanes.lane_index, lanes.ids
    left: dict[str, str] = {}
    right: dict[str, str] = {}
    for rows in _group_lanes(lanes).values():
        by_index = {}
        for row in rows:
            if math.isfinite(lane_index[row]):
                by_index.setdefault(int(lane_index[row]), lane_ids[row])
        for row in rows:
            if math.isfinite(lane_index[row]):
                k = int(lane_index[row])
                left[lane_ids[row]] = by_index.get(k - 1, "")
                right[lane_ids[row]] = by_index.get(k + 1, "")
    return left, right


def _lanes(reader: _Reader, lane_rows: _Rows, conn_rows: _Rows) -> dict[str, Lane]:
    """Lanes and lane connectors, in fid order, with the lane graph."""
    assert conn_rows.exit_lane is not None and conn_rows.entry_lane is not None
    lane_ids, conn_ids = lane_rows.ids, conn_rows.ids
    exit_lane, entry_lane = conn_rows.exit_lane, conn_rows.entry_lane
    # graph (navsim.md §2 "Graph semantics"): a lane's incoming edges are the connectors
    # whose entry_lane_fid is the lane, its outgoing the connectors whose exit_lane_fid is it
    lane_in: dict[str, list[str]] = {i: [] for i in lane_ids}
    lane_out: dict[str, list[str]] = {i: [] for i in lane_ids}
    for connector_id, src, dst in zip(conn_ids, exit_lane, entry_lane, strict=True):
        if dst in lane_in:
            lane_in[dst].append(connector_id)
        if src in lane_out:
            lane_out[src].append(connector_id)
    left, right = _neighbours(lane_rows)
    lanes: dict[str, Lane] = {}
    for k, lane_id in enumerate(lane_ids):
        lanes[lane_id] = Lane(
            id=lane_id,
            name=lane_rows.names[k],
            layer=LANE,
            roadblock_id=lane_rows.group[k],
            polygon=lane_rows.polys[k],
            centerline=lane_rows.lines[k],
            speed_limit_mps=lane_rows.speed[k],
            width=lane_rows.widths[k],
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
            name=conn_rows.names[k],
            layer=LANE_CONNECTOR,
            roadblock_id=conn_rows.group[k],
            polygon=conn_rows.polys[k],
            centerline=conn_rows.lines[k],
            speed_limit_mps=conn_rows.speed[k],
            width=conn_rows.widths[k],
            incoming=[exit_lane[k]] if exit_lane[k] else [],  # exit_lane_fid = incoming lane
            outgoing=[entry_lane[k]] if entry_lane[k] else [],  # entry_lane_fid = outgoing lane
        )
    return {i: lanes[i] for i in _by_fid(lanes)}


def _areas(reader: _Reader, area_tables: dict[str, _Layer]) -> dict[str, Area]:
    """Areas (intersections, carpark_areas, crosswalks, walkways), in fid order."""
    areas: dict[str, Area] = {}
    for layer_name, table in area_tables.items():
        ids = table.ids()
        for object_id, area_name, geom in zip(ids, _names(table, ids), table.geoms, strict=True):
            if object_id in areas:
                raise reader.fail(f"fid {object_id} is in two area layers", layer_name)
            polygon = reader.ring(geom, layer_name, object_id)
            areas[object_id] = Area(object_id, area_name, AREA_LAYERS[layer_name], polygon)
    return {i: areas[i] for i in _by_fid(areas)}


def _roadblocks(
    reader: _Reader,
    path: Path,
    groups_t: _Layer,
    gconn_t: _Layer,
    lane_rows: _Rows,
    conn_rows: _Rows,
    areas: dict[str, Area],
) -> dict[str, Roadblock]:
    """ROADBLOCK (lane_groups_polygons) and ROADBLOCK_CONNECTOR (lane_group_connectors)."""
    assert lane_rows.lane_index is not None
    lane_ids, lane_index, group_lanes = lane_rows.ids, lane_rows.lane_index, _group_lanes(lane_rows)
    conn_ids, conn_group = conn_rows.ids, conn_rows.group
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
    return {i: roadblocks[i] for i in _by_fid(roadblocks)}


def _crs_and_offset(
    meta_rows: dict[str, str | None], target: str, name: str
) -> tuple[str, tuple[float, float]]:
    """crs / origin_offset: ours recorded in drift_* rows when they still describe the file's
    projectedCoordSystem; a real nuPlan map is in projectedCoordSystem itself, offset (0, 0)."""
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
    return crs, offset
