"""Map model in NAVSIM's semantic layers (navsim.md §2), stored once per network.

A scene names its ``map_name``; :meth:`MapLayers.patch` returns the objects whose geometry
intersects the axis-aligned square of half-size 100 m around the ego centre, exactly the
selection of NAVSIM's ``PDMDrivableMap.from_simulation`` (navsim.md §2 "What the scorer uses").
All coordinates are global metres (x east, y north), float64.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import shapely
from shapely import STRtree
from shapely.geometry import Polygon

MAP_RADIUS = 100.0  # navsim.md §2 / §3.14: map_radius, half-size of the square patch

LANE = "LANE"
LANE_CONNECTOR = "LANE_CONNECTOR"
ROADBLOCK = "ROADBLOCK"
ROADBLOCK_CONNECTOR = "ROADBLOCK_CONNECTOR"
INTERSECTION = "INTERSECTION"
CARPARK_AREA = "CARPARK_AREA"
WALKWAY = "WALKWAY"
CROSSWALK = "CROSSWALK"
# navsim.md §2: drivable area for DAC = ROADBLOCK ∪ INTERSECTION ∪ CARPARK_AREA
DRIVABLE_LAYERS = (ROADBLOCK, INTERSECTION, CARPARK_AREA)


@dataclass
class Lane:
    """A LANE or LANE_CONNECTOR with its baseline path (navsim.md §2 BASELINE_PATHS)."""

    id: str
    name: str  # the source's own id (SUMO lane id, nuPlan fid)
    layer: str  # LANE | LANE_CONNECTOR
    roadblock_id: str  # lane_group_fid, or lane_group_connector_fid for a connector
    polygon: np.ndarray  # (P, 2) exterior ring, not closed
    centerline: np.ndarray  # (C, 2) baseline path vertices in driving direction
    speed_limit_mps: float
    width: float
    incoming: list[str] = field(default_factory=list)  # lane / connector ids entering this one
    outgoing: list[str] = field(default_factory=list)
    left_neighbor: str = ""  # adjacent lane of the same roadblock, "" if none (for markings)
    right_neighbor: str = ""


@dataclass
class Roadblock:
    """A ROADBLOCK (lane group) or ROADBLOCK_CONNECTOR (lane group connector)."""

    id: str
    name: str
    layer: str  # ROADBLOCK | ROADBLOCK_CONNECTOR
    polygon: np.ndarray  # (P, 2)
    lane_ids: list[str]
    incoming: list[str] = field(default_factory=list)
    outgoing: list[str] = field(default_factory=list)
    intersection_id: str = ""  # for connectors: the junction they cross


@dataclass
class Area:
    """A plain polygon layer object: INTERSECTION, CARPARK_AREA, WALKWAY, CROSSWALK."""

    id: str
    name: str
    layer: str
    polygon: np.ndarray  # (P, 2)


@dataclass
class MapLayers:
    """Every map object of one network (or of one patch of it)."""

    name: str
    lanes: dict[str, Lane]
    roadblocks: dict[str, Roadblock]
    areas: dict[str, Area]
    crs: str = ""  # projected CRS of the coordinates, e.g. "+proj=utm +zone=33 ..."
    origin_offset: tuple[float, float] = (0.0, 0.0)  # add to x, y to get the CRS coordinates
    _index: tuple[STRtree, list[tuple[str, str]]] | None = field(default=None, repr=False)

    # ---- queries -------------------------------------------------------------------------
    def _tree(self) -> tuple[STRtree, list[tuple[str, str]]]:
        if self._index is None:
            keys: list[tuple[str, str]] = []
            geoms = []
            for kind, table in (("lane", self.lanes), ("roadblock", self.roadblocks)):
                for object_id, obj in table.items():
                    keys.append((kind, object_id))
                    geoms.append(Polygon(obj.polygon))
            for object_id, area in self.areas.items():
                keys.append(("area", object_id))
                geoms.append(Polygon(area.polygon))
            self._index = (STRtree(geoms), keys)
        return self._index

    def patch(self, center_xy: np.ndarray, radius: float = MAP_RADIUS) -> MapLayers:
        """Objects intersecting the square [x ± radius] × [y ± radius] (navsim.md §2)."""
        tree, keys = self._tree()
        x, y = float(center_xy[0]), float(center_xy[1])
        hits = tree.query(shapely.box(x - radius, y - radius, x + radius, y + radius), "intersects")
        lanes, roadblocks, areas = {}, {}, {}
        for i in sorted(hits):
            kind, object_id = keys[i]
            if kind == "lane":
                lanes[object_id] = self.lanes[object_id]
            elif kind == "roadblock":
                roadblocks[object_id] = self.roadblocks[object_id]
            else:
                areas[object_id] = self.areas[object_id]
        return MapLayers(self.name, lanes, roadblocks, areas, self.crs, self.origin_offset)

    def drivable_polygons(self) -> list[np.ndarray]:
        """Polygons of the DAC drivable set: roadblocks, intersections, carparks (navsim.md §2)."""
        polys = [rb.polygon for rb in self.roadblocks.values() if rb.layer == ROADBLOCK]
        polys += [a.polygon for a in self.areas.values() if a.layer in DRIVABLE_LAYERS]
        return polys

    def drivable_area(self) -> shapely.Geometry:
        """Union of :meth:`drivable_polygons` as one shapely geometry."""
        return shapely.union_all([Polygon(p).buffer(0) for p in self.drivable_polygons()])

    def areas_of(self, layer: str) -> list[Area]:
        return [a for a in self.areas.values() if a.layer == layer]

    def lanes_of(self, layer: str) -> list[Lane]:
        return [lane for lane in self.lanes.values() if lane.layer == layer]

    # ---- storage as plain data (drift.data.records: arrays + JSON, no pickle) ---------------
    def to_plain(self) -> dict[str, Any]:
        """The layers as dicts, lists, strings, numbers and arrays (no spatial index)."""

        def rows(table: dict) -> list[dict[str, Any]]:
            return [
                {"key": key, **{f.name: getattr(obj, f.name) for f in fields(obj)}}
                for key, obj in table.items()
            ]

        return {
            "name": self.name,
            "crs": self.crs,
            "origin_offset": list(self.origin_offset),
            "lanes": rows(self.lanes),
            "roadblocks": rows(self.roadblocks),
            "areas": rows(self.areas),
        }

    @classmethod
    def from_plain(cls, plain: Any) -> MapLayers:
        """Inverse of :meth:`to_plain`; ValueError (one line) for data of another shape."""
        try:
            tables = {}
            for name, kind in (("lanes", Lane), ("roadblocks", Roadblock), ("areas", Area)):
                names = [f.name for f in fields(kind)]
                table = {}
                for row in plain[name]:
                    obj = kind(**{k: row[k] for k in names})
                    if not isinstance(obj.polygon, np.ndarray) or not isinstance(row["key"], str):
                        raise TypeError(f"{name} {row['key']!r}: polygon is not an array")
                    table[row["key"]] = obj
                tables[name] = table
            x, y = (float(v) for v in plain["origin_offset"])
            return cls(
                str(plain["name"]), tables["lanes"], tables["roadblocks"], tables["areas"],
                str(plain["crs"]), (x, y),
            )  # fmt: skip
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"not map layers ({type(exc).__name__}: {exc})") from None
