"""nuPlan-style GeoPackage maps (navsim.md §2): write → read round trip, layers, CRS, errors."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pyogrio
import pyogrio.raw
import pyproj
import pytest
import shapely

from drift.data.map import LANE, ROADBLOCK, ROADBLOCK_CONNECTOR, MapLayers
from drift.data.navsim.gpkg import NUPLAN_LAYERS, REQUIRED_LAYERS, local_crs
from drift.data.navsim.gpkg_reader import read_gpkg
from drift.data.navsim.gpkg_writer import write_gpkg
from drift.data.synth.sim_inputs import network_index
from drift.errors import CacheError, DriftError

# pytest-xdist (pyproject.toml): the module on one worker, its GPKG written once
pytestmark = pytest.mark.xdist_group("test_navsim_gpkg")


@pytest.fixture(scope="module")
def bs3d() -> MapLayers:
    return network_index("bs3d").layers


@pytest.fixture(scope="module")
def gpkg(bs3d: MapLayers, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("gpkg") / "bs3d.gpkg"
    write_gpkg(bs3d, path)
    return path


@pytest.fixture(scope="module")
def read_back(gpkg: Path) -> MapLayers:
    return read_gpkg(gpkg, "bs3d")


def _copy_gpkg(
    src: Path,
    dst: Path,
    skip: tuple[str, ...] = (),
    crs: str | None = None,
    meta: dict[str, str | None] | None = None,
    drop_rows: dict[str, int] | None = None,
    drop_fields: tuple[str, ...] = (),
) -> None:
    """Rebuild ``src`` layer by layer (fids kept): without ``skip`` layers or ``drop_fields``
    columns, geometries reprojected to ``crs``, meta rows replaced (None removes the row), the
    first ``drop_rows[layer]`` rows dropped."""
    pyogrio.set_gdal_config_options({"OGR_SQLITE_SYNCHRONOUS": "OFF"})  # a scratch file: fast
    try:
        _copy_layers(src, dst, skip, crs, meta, drop_rows or {}, drop_fields)
    finally:
        pyogrio.set_gdal_config_options({"OGR_SQLITE_SYNCHRONOUS": None})


def _copy_layers(src, dst, skip, crs, meta, drop_rows, drop_fields) -> None:
    for layer, _ in pyogrio.list_layers(src):
        if layer in skip:
            continue
        info, fids, wkb, data = pyogrio.raw.read(src, layer=layer, return_fids=True)
        keep = [k for k, f in enumerate(info["fields"]) if f not in drop_fields]
        fields = [info["fields"][k] for k in keep]
        data = [data[k] for k in keep]
        if layer == "meta" and meta:
            rows = dict(zip(data[0], data[1], strict=True))
            rows.update(meta)
            rows = {k: v for k, v in rows.items() if v is not None}
            data = [np.array(list(rows), dtype=object), np.array(list(rows.values()), dtype=object)]
            fids = np.arange(1, len(rows) + 1)
        layer_crs = info["crs"]
        if wkb is not None and crs is not None:
            to = pyproj.Transformer.from_crs(layer_crs, crs, always_xy=True)
            geoms = shapely.transform(
                shapely.from_wkb(wkb), lambda xy, to=to: np.column_stack(to.transform(*xy.T))
            )
            wkb = shapely.to_wkb(geoms, flavor="iso")
            layer_crs = crs
        if layer in drop_rows:
            keep = slice(drop_rows[layer], None)
            fids, data = fids[keep], [d[keep] for d in data]
            wkb = None if wkb is None else wkb[keep]
        pyogrio.raw.write(
            dst,
            wkb,
            [np.asarray(fids, dtype=np.int64), *data],
            ["fid", *fields],
            layer=layer,
            driver="GPKG",
            geometry_type=info["geometry_type"],
            crs=layer_crs if wkb is not None else None,
            promote_to_multi=False,
        )


# ---- (1) round trip ------------------------------------------------------------------------
def test_round_trip_is_bit_exact(bs3d: MapLayers, read_back: MapLayers) -> None:
    # we write the extra columns name and width, so every field round-trips, names included
    for table in ("lanes", "roadblocks", "areas"):
        ours, theirs = getattr(bs3d, table), getattr(read_back, table)
        assert list(ours) == list(theirs), table  # same keys in the same (fid) order
        for object_id, obj in ours.items():
            got = theirs[object_id]
            for f in dataclasses.fields(obj):
                a, b = getattr(obj, f.name), getattr(got, f.name)
                if isinstance(a, np.ndarray):
                    assert b.dtype == np.float64 and np.array_equal(a, b), (
                        table,
                        object_id,
                        f.name,
                    )
                else:
                    assert a == b, (table, object_id, f.name, a, b)
    assert read_back.crs == bs3d.crs and read_back.origin_offset == bs3d.origin_offset
    assert read_back.name == "bs3d"


def test_lane_index_follows_nuplan_left_to_right(bs3d: MapLayers, gpkg: Path) -> None:
    # nuPlan: lane_index 0 is the leftmost lane; our lane_ids[0] is the rightmost
    info, fids, _, data = pyogrio.raw.read(gpkg, layer="lanes_polygons", return_fids=True)
    index = dict(
        zip(fids.tolist(), data[list(info["fields"]).index("lane_index")].tolist(), strict=True)
    )
    multi = [
        rb for rb in bs3d.roadblocks.values() if rb.layer == ROADBLOCK and len(rb.lane_ids) > 1
    ]
    assert multi
    for rb in multi:
        n = len(rb.lane_ids)
        assert [index[int(i)] for i in rb.lane_ids] == list(range(n - 1, -1, -1))


def test_write_is_atomic_and_validates_first(bs3d: MapLayers, tmp_path: Path) -> None:
    path = tmp_path / "m.gpkg"
    path.write_bytes(b"old")
    bad = dataclasses.replace(bs3d, areas={**bs3d.areas})
    first = next(iter(bad.areas.values()))
    bad.areas["x"] = dataclasses.replace(first, id="not-a-fid")
    with pytest.raises(DriftError, match="not-a-fid"):
        write_gpkg(bad, path)
    assert path.read_bytes() == b"old"
    write_gpkg(bs3d, path)
    assert os.listdir(tmp_path) == ["m.gpkg"]  # no temp or journal files left
    assert path.read_bytes()[:16] == b"SQLite format 3\x00"


# ---- (2) layers ----------------------------------------------------------------------------
def test_all_nuplan_layers_are_listed(gpkg: Path) -> None:
    names = [str(layer) for layer, _ in pyogrio.list_layers(gpkg)]
    assert set(NUPLAN_LAYERS) <= set(names)
    assert set(REQUIRED_LAYERS) <= set(NUPLAN_LAYERS)
    # navsim.md §2 names
    for layer in (
        "lanes_polygons",
        "lane_connectors",
        "gen_lane_connectors_scaled_width_polygons",
        "lane_groups_polygons",
        "lane_group_connectors",
        "baseline_paths",
        "intersections",
        "carpark_areas",
        "crosswalks",
        "walkways",
        "stop_polygons",
        "road_segments",
        "generic_drivable_areas",
        "boundaries",
        "meta",
    ):
        assert layer in names
    info, _, _, data = pyogrio.raw.read(gpkg, layer="meta")
    rows = dict(zip(*data, strict=True))
    assert pyproj.CRS(rows["projectedCoordSystem"]) == pyproj.CRS(
        pyogrio.read_info(gpkg, layer="lanes_polygons")["crs"]
    )


# The geometry type of every layer nuPlan's map API reads, as in the real nuPlan maps:
# nuplan-devkit nuplan/database/maps_db/map_api.py (NuPlanMapWrapper.vector_polygon_layers,
# vector_line_layers = lane_connectors and boundaries, vector_point_layers = traffic_lights);
# baseline_paths are linestrings and gen_lane_connectors_scaled_width_polygons polygons
# (nuplan/common/maps/nuplan_map/lane_connector.py: baseline_path.linestring, polygon)
NUPLAN_GEOMETRY = {
    "lanes_polygons": "Polygon",
    "intersections": "Polygon",
    "generic_drivable_areas": "Polygon",
    "walkways": "Polygon",
    "carpark_areas": "Polygon",
    "crosswalks": "Polygon",
    "lane_group_connectors": "Polygon",
    "lane_groups_polygons": "Polygon",
    "road_segments": "Polygon",
    "stop_polygons": "Polygon",
    "gen_lane_connectors_scaled_width_polygons": "Polygon",
    "lane_connectors": "LineString",
    "boundaries": "LineString",
    "baseline_paths": "LineString",
    "traffic_lights": "Point",
}


def test_every_layer_nuplan_reads_has_its_geometry(bs3d: MapLayers, gpkg: Path) -> None:
    # GPKGMapsDB.load_vector_layer reprojects every layer it reads with GeoDataFrame.to_crs: an
    # attribute-only table (a plain DataFrame) or a layer without CRS fails there
    for layer, geometry_type in NUPLAN_GEOMETRY.items():
        info = pyogrio.read_info(gpkg, layer=layer)
        assert info["geometry_type"] == geometry_type, layer
        assert pyproj.CRS(info["crs"]) == pyproj.CRS(local_crs(bs3d)), layer
    # lane connectors: their baseline path, in fid order; nuPlan's lookups by column
    info, fids, wkb, data = pyogrio.raw.read(gpkg, layer="lane_connectors", return_fids=True)
    connectors = [lane for lane in bs3d.lanes.values() if lane.layer != LANE]
    assert fids.tolist() == [int(c.id) for c in connectors]
    for geom, connector in zip(shapely.from_wkb(wkb), connectors, strict=True):
        assert np.array_equal(shapely.get_coordinates(geom), connector.centerline)
    assert set(data[list(info["fields"]).index("traffic_light_stop_line_fids")]) == {""}
    # nuplan_map.py::_get_lane finds a lane by lane_fid, the lane's fid
    info, fids, _, data = pyogrio.raw.read(gpkg, layer="lanes_polygons", return_fids=True)
    assert data[list(info["fields"]).index("lane_fid")].tolist() == fids.tolist()
    assert "stop_polygon_type_fid" in pyogrio.read_info(gpkg, layer="stop_polygons")["fields"]


def _as_real_nuplan(src: Path, dst: Path, projected: str) -> None:
    """``src`` rewritten in the real nuPlan maps' layout: geometry layers in lon/lat (EPSG:4326)
    with ``meta`` naming the projected CRS, polygons as MultiPolygons, a ``creator_id`` column
    on every layer (real maps carry more columns than nuPlan reads), no name / width columns and
    no drift_* meta rows."""
    pyogrio.set_gdal_config_options({"OGR_SQLITE_SYNCHRONOUS": "OFF"})  # a scratch file: fast
    try:
        for layer, _ in pyogrio.list_layers(src):
            info, fids, wkb, data = pyogrio.raw.read(src, layer=layer, return_fids=True)
            keep = [k for k, f in enumerate(info["fields"]) if f not in ("name", "width")]
            fields, data = [info["fields"][k] for k in keep], [data[k] for k in keep]
            geometry_type = info["geometry_type"]
            if layer == "meta":
                rows = dict(zip(data[0], data[1], strict=True))
                rows = {k: v for k, v in rows.items() if not k.startswith("drift_")}
                rows["projectedCoordSystem"] = projected
                data = [np.array(list(rows), dtype=object), np.array(list(rows.values()), object)]
                fids = np.arange(1, len(rows) + 1)
            if wkb is not None:
                to = pyproj.Transformer.from_crs(info["crs"], "EPSG:4326", always_xy=True)
                geoms = shapely.transform(
                    shapely.from_wkb(wkb), lambda xy, to=to: np.column_stack(to.transform(*xy.T))
                )
                if geometry_type == "Polygon":
                    geoms = [shapely.MultiPolygon([g]) for g in geoms]
                    geometry_type = "MultiPolygon"
                wkb = shapely.to_wkb(np.array(geoms, dtype=object), flavor="iso")
            pyogrio.raw.write(
                dst,
                wkb,
                [np.asarray(fids, dtype=np.int64), *data, np.arange(len(fids), dtype=np.int64)],
                ["fid", *fields, "creator_id"],
                layer=layer,
                driver="GPKG",
                geometry_type=geometry_type,
                crs="EPSG:4326" if wkb is not None else None,
                promote_to_multi=False,
            )
    finally:
        pyogrio.set_gdal_config_options({"OGR_SQLITE_SYNCHRONOUS": None})


def test_reader_reads_the_real_nuplan_layout(bs3d: MapLayers, gpkg: Path, tmp_path) -> None:
    real = tmp_path / "real.gpkg"
    _as_real_nuplan(gpkg, real, bs3d.crs)
    assert pyogrio.read_info(real, layer="lanes_polygons")["geometry_type"] == "MultiPolygon"
    assert pyogrio.read_info(real, layer="lane_connectors")["geometry_type"] == "LineString"
    assert "creator_id" in pyogrio.read_info(real, layer="lane_connectors")["fields"]
    got = read_gpkg(real, "bs3d")
    assert got.crs == bs3d.crs and got.origin_offset == (0.0, 0.0)
    offset = np.asarray(bs3d.origin_offset)
    for table in ("lanes", "roadblocks", "areas"):
        ours, theirs = getattr(bs3d, table), getattr(got, table)
        assert list(ours) == list(theirs), table
        for object_id, obj in ours.items():
            np.testing.assert_allclose(
                theirs[object_id].polygon, obj.polygon + offset, rtol=0, atol=1e-6
            )
            assert theirs[object_id].layer == obj.layer
    for object_id, lane in bs3d.lanes.items():
        theirs = got.lanes[object_id]
        np.testing.assert_allclose(theirs.centerline, lane.centerline + offset, rtol=0, atol=1e-6)
        assert (theirs.incoming, theirs.outgoing) == (lane.incoming, lane.outgoing)
        assert (theirs.left_neighbor, theirs.right_neighbor, theirs.roadblock_id) == (
            lane.left_neighbor,
            lane.right_neighbor,
            lane.roadblock_id,
        )
    for object_id, rb in bs3d.roadblocks.items():
        theirs = got.roadblocks[object_id]
        assert (theirs.lane_ids, theirs.incoming, theirs.outgoing) == (
            rb.lane_ids,
            rb.incoming,
            rb.outgoing,
        )


def test_read_without_extra_columns_like_real_nuplan(bs3d: MapLayers, gpkg: Path, tmp_path) -> None:
    # a nuPlan map has no name / width columns and no drift_* meta rows
    plain = tmp_path / "plain.gpkg"
    meta = {"drift_crs": None, "drift_origin_offset": None, "drift_format": None}
    _copy_gpkg(gpkg, plain, meta=meta, drop_fields=("name", "width"))
    assert "name" not in pyogrio.read_info(plain, layer="lanes_polygons")["fields"]
    got = read_gpkg(plain, "bs3d")
    assert got.crs == local_crs(bs3d) and got.origin_offset == (0.0, 0.0)
    lane = next(iter(got.lanes.values()))
    assert lane.name == lane.id
    for object_id, ours in bs3d.lanes.items():
        theirs = got.lanes[object_id]
        assert np.array_equal(ours.polygon, theirs.polygon)
        assert (ours.incoming, ours.outgoing) == (theirs.incoming, theirs.outgoing)
        # width = polygon area / centerline length: close to the lane width for straight lanes
        assert theirs.width > 0
    straight = [
        lane for lane in bs3d.lanes.values() if lane.layer == LANE and len(lane.centerline) == 2
    ]
    for lane in straight[:20]:
        assert got.lanes[lane.id].width == pytest.approx(lane.width, rel=1e-6)
    for object_id, rb in bs3d.roadblocks.items():
        if rb.layer == ROADBLOCK_CONNECTOR:
            # without names, intersection_id is the intersection's fid
            area = got.areas[got.roadblocks[object_id].intersection_id]
            assert bs3d.areas[area.id].name == rb.intersection_id


# ---- (3) reprojection ------------------------------------------------------------------------
def test_layers_in_another_crs_are_reprojected(bs3d: MapLayers, gpkg: Path, tmp_path) -> None:
    # nuPlan style: layers stored in lon/lat, meta naming the UTM zone of the map
    dst = tmp_path / "lonlat.gpkg"
    _copy_gpkg(gpkg, dst, crs="EPSG:4326", meta={"projectedCoordSystem": bs3d.crs})
    got = read_gpkg(dst, "bs3d")
    assert got.crs == bs3d.crs and got.origin_offset == (0.0, 0.0)  # drift_* rows no longer fit
    # expected: pyproj on the stored lon/lat
    _, _, wkb, _ = pyogrio.raw.read(dst, layer="lanes_polygons", return_fids=True)
    to_utm = pyproj.Transformer.from_crs("EPSG:4326", bs3d.crs, always_xy=True)
    lonlat = shapely.get_coordinates(shapely.get_exterior_ring(shapely.from_wkb(wkb[0])))
    first = next(lane for lane in bs3d.lanes.values() if lane.layer == LANE)
    np.testing.assert_array_equal(
        got.lanes[first.id].polygon, np.column_stack(to_utm.transform(*lonlat[:-1].T))
    )
    # and everything equals our coordinates + origin_offset, up to the lon/lat round trip
    offset = np.asarray(bs3d.origin_offset)
    for table in ("lanes", "roadblocks", "areas"):
        for object_id, obj in getattr(bs3d, table).items():
            theirs = getattr(got, table)[object_id]
            np.testing.assert_allclose(theirs.polygon, obj.polygon + offset, rtol=0, atol=1e-6)
    for object_id, lane in bs3d.lanes.items():
        np.testing.assert_allclose(
            got.lanes[object_id].centerline, lane.centerline + offset, rtol=0, atol=1e-6
        )
        assert got.lanes[object_id].outgoing == lane.outgoing


def test_local_crs_places_the_map_where_its_crs_does(bs3d: MapLayers) -> None:
    local = local_crs(bs3d)
    assert local.startswith("+proj=tmerc +lat_0=0 +lon_0=9 +k=0.9996 +x_0=-104099.6 ")
    xy = np.concatenate([lane.centerline for lane in bs3d.lanes.values()])
    a = pyproj.Transformer.from_crs(local, "EPSG:4326", always_xy=True).transform(*xy.T)
    b = pyproj.Transformer.from_crs(bs3d.crs, "EPSG:4326", always_xy=True).transform(
        *(xy + np.asarray(bs3d.origin_offset)).T
    )
    np.testing.assert_allclose(np.column_stack(a), np.column_stack(b), rtol=0, atol=1e-9)
    # southern hemisphere and an empty crs (local engineering CRS: tmerc with the offsets)
    south = dataclasses.replace(bs3d, crs="+proj=utm +zone=56 +south +datum=WGS84 +units=m")
    assert "+lon_0=153 " in local_crs(south) and "+y_0=4207846.26 " in local_crs(south)
    a = pyproj.Transformer.from_crs(local_crs(south), south.crs, always_xy=True).transform(*xy.T)
    np.testing.assert_allclose(np.column_stack(a), xy + np.asarray(south.origin_offset), atol=1e-6)
    empty = local_crs(dataclasses.replace(bs3d, crs=""))
    assert empty.startswith("+proj=tmerc +lat_0=0 +lon_0=0 +k=1 +x_0=-604099.6 +y_0=-5792153.74 ")
    assert pyproj.CRS(empty).is_projected


# ---- (4) malformed files ---------------------------------------------------------------------
def test_missing_required_layer(gpkg: Path, tmp_path: Path) -> None:
    dst = tmp_path / "nolanes.gpkg"
    _copy_gpkg(gpkg, dst, skip=("lanes_polygons",))
    with pytest.raises(CacheError, match="lanes_polygons") as err:
        read_gpkg(dst, "x")
    assert str(dst) in str(err.value) and "\n" not in str(err.value)
    # optional layers may be missing
    dst = tmp_path / "nowalk.gpkg"
    _copy_gpkg(gpkg, dst, skip=("walkways", "crosswalks", "carpark_areas"))
    assert all(a.layer == "INTERSECTION" for a in read_gpkg(dst, "x").areas.values())


def test_meta_without_projected_crs(gpkg: Path, tmp_path: Path) -> None:
    dst = tmp_path / "nometa.gpkg"
    _copy_gpkg(gpkg, dst, meta={"projectedCoordSystem": None})
    with pytest.raises(CacheError, match="meta.*projectedCoordSystem") as err:
        read_gpkg(dst, "x")
    assert str(dst) in str(err.value)


def test_lane_without_baseline_path(gpkg: Path, tmp_path: Path) -> None:
    dst = tmp_path / "nopath.gpkg"
    _copy_gpkg(gpkg, dst, drop_rows={"baseline_paths": 1})
    with pytest.raises(CacheError, match="no baseline path") as err:
        read_gpkg(dst, "x")
    assert str(dst) in str(err.value) and "baseline_paths" in str(err.value)


def test_truncated_missing_and_foreign_files(gpkg: Path, tmp_path: Path) -> None:
    data = gpkg.read_bytes()
    cases = {
        "truncated.gpkg": data[: len(data) // 2],
        "header.gpkg": data[:100],
        "text.gpkg": b"not a geopackage\n",
        "empty.gpkg": b"",
    }
    for name, blob in cases.items():
        path = tmp_path / name
        path.write_bytes(blob)
        with pytest.raises(CacheError) as err:
            read_gpkg(path, "x")
        message = str(err.value)
        assert str(path) in message and "\n" not in message, message
    with pytest.raises(CacheError, match="not found") as err:
        read_gpkg(tmp_path / "absent.gpkg", "x")
    assert "absent.gpkg" in str(err.value)


# ---- (5) patches ---------------------------------------------------------------------------
def test_patch_selects_the_same_objects(bs3d: MapLayers, read_back: MapLayers) -> None:
    lanes = list(bs3d.lanes.values())
    centres = [lanes[k].centerline[0] for k in (0, len(lanes) // 3, len(lanes) // 2, -1)]
    for centre in centres:
        a, b = bs3d.patch(centre), read_back.patch(centre)
        assert a.lanes and list(a.lanes) == list(b.lanes)
        assert list(a.roadblocks) == list(b.roadblocks)
        assert list(a.areas) == list(b.areas)
