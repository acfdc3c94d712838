"""A SUMO network as NAVSIM map layers (sumo.md "Mapping a SUMO net onto NAVSIM's map semantics").

| NAVSIM layer        | SUMO source                                                      |
|---------------------|------------------------------------------------------------------|
| LANE                | passenger lane of a normal edge: shape buffered by width/2, flat caps |
| LANE_CONNECTOR      | one connection (from lane → to lane) with its internal lane(s)  |
| ROADBLOCK           | normal edge: union of its lanes' polygons                        |
| ROADBLOCK_CONNECTOR | the connectors joining one incoming edge to one outgoing edge    |
| INTERSECTION        | convex hull of junction shape ∪ its connectors (see note)        |
| WALKWAY             | sidewalk lanes (pedestrian only), for the camera and pedestrians |

Baseline paths: SUMO stores a straight lane as its two end points, while nuPlan's baseline paths
have a vertex every 2–30 cm (motional/nuplan-devkit issue #89). NAVSIM's route correction picks
the ego's roadblock by its lanes' nearest baseline *vertex* (< 3 m, navsim.md §3.14 step 1), so
on SUMO's sparse shapes an ego in the middle of a long lane is judged off its route: the route is
re-linked through a detour and the centerline runs backwards (3 of 100 smoke test scenes at the
takeover; most closed-loop PDM-Closed episodes at some decision). Every lane and connector
baseline therefore gets evenly spaced vertices at most ``baseline_spacing_m`` apart (default
:data:`BASELINE_SPACING_M`, ``data.synth.baseline_spacing_m``; 0 keeps SUMO's own vertices, the
maps built before). The shape is unchanged: lengths, interpolation and polygons are the same.

Note (deliberate deviation, documented): NAVSIM's drivable set has no connector polygons, so a
junction whose SUMO shape does not cover its internal lanes would make the human leave the
drivable area inside every such junction, and a turning car's swept corners leave even the union
of shape and turning strips. The INTERSECTION polygon is therefore the convex hull of the junction
shape and its connector polygons (``intersection_hull=False`` keeps the plain union).

About 400 lines: one conversion, every NAVSIM layer from one SUMO net, whose stages share one id
counter and one set of tables (``_IndexBuilder``).
"""

from __future__ import annotations

import gzip
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from xml.etree import ElementTree

import numpy as np
import shapely
from shapely.geometry import LineString, MultiPolygon, Polygon

from drift.data.geometry import densify_polyline
from drift.data.map import (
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
from drift.data.synth.networks import network_path

MIN_CONNECTOR_LENGTH = 0.2  # m: a connection without an internal lane still gets a connector
# SUMO lane widths stop at the lane markings; a real road surface (nuPlan's roadblock polygons)
# reaches the curb. The roadblock (DAC drivable area) is the lanes' union grown by this margin.
ROADBLOCK_MARGIN_M = 0.3
# nuPlan's baselines have a vertex every 2–30 cm (nuplan-devkit issue #89); NAVSIM reads only the
# nearest vertex (< 3 m) and linear interpolation between vertices, so any spacing well under 3 m
# gives NAVSIM's answers; 1 m keeps maps and cached centerlines small (module docstring)
BASELINE_SPACING_M = 1.0
# Junction corners are rounded by curb radii that SUMO's shapes omit; the INTERSECTION polygon is
# grown by this margin so a car's swept corners in a tight turn stay on the junction's surface.
INTERSECTION_MARGIN_M = 1.0


@dataclass
class NetworkIndex:
    """MapLayers of one network plus the SUMO-id lookups the simulation needs."""

    layers: MapLayers
    lane_of_sumo: dict[str, str]  # SUMO lane id (normal or internal) → map lane / connector id
    connector_of: dict[tuple[str, str], str]  # (from SUMO lane, to SUMO lane) → connector id
    roadblock_of_edge: dict[str, str]  # SUMO edge id → roadblock id
    roadblock_connector_of: dict[tuple[str, str], str]  # (from edge, to edge) → connector id
    tl_links: dict[str, list[list[str]]] = field(
        default_factory=dict
    )  # tls → link idx → connector ids
    passenger_edges: list[str] = field(default_factory=list)
    pedestrian_edges: list[str] = field(default_factory=list)
    edge_length: dict[str, float] = field(default_factory=dict)
    edge_midpoint: dict[str, tuple[float, float]] = field(default_factory=dict)
    junction_xy: dict[str, tuple[float, float]] = field(
        default_factory=dict
    )  # connector id → junction
    turnarounds: set[str] = field(default_factory=set)  # connectors of U-turn connections ('t')


def _ring(geometry: shapely.Geometry) -> np.ndarray:
    """Exterior ring (P, 2) of a polygon, without the closing vertex."""
    coords = np.asarray(geometry.exterior.coords, dtype=np.float64)
    return coords[:-1]


def _polygon_parts(geometry: shapely.Geometry) -> list[Polygon]:
    geometry = geometry.buffer(0)
    if isinstance(geometry, Polygon):
        return [geometry] if not geometry.is_empty else []
    if isinstance(geometry, MultiPolygon):
        return [g for g in geometry.geoms if g.area > 0.5]
    return [g for g in getattr(geometry, "geoms", []) if isinstance(g, Polygon) and g.area > 0.5]


def _single_polygon(parts: list[shapely.Geometry]) -> Polygon:
    """Union of adjacent pieces as one polygon; closes float slivers, else the convex hull."""
    merged = (
        shapely.union_all(parts).buffer(0.05, join_style="mitre").buffer(-0.05, join_style="mitre")
    )
    if isinstance(merged, Polygon) and not merged.is_empty:
        return Polygon(merged.exterior)
    return shapely.union_all(parts).convex_hull


def _lane_polygon(shape: np.ndarray, width: float) -> Polygon:
    line = LineString(shape)
    poly = line.buffer(width / 2, cap_style="flat", join_style="mitre", mitre_limit=3.0)
    parts = _polygon_parts(poly)
    return max(parts, key=lambda p: p.area) if parts else line.buffer(width / 2)


def build_network_index(
    name: str,
    intersection_hull: bool = True,
    roadblock_margin_m: float = ROADBLOCK_MARGIN_M,
    intersection_margin_m: float = INTERSECTION_MARGIN_M,
    baseline_spacing_m: float = BASELINE_SPACING_M,
) -> NetworkIndex:
    """Read a named network with sumolib and convert it (about 1 s for DRT).

    ``intersection_hull``: INTERSECTION = convex hull of (junction shape ∪ its connectors).
    ``baseline_spacing_m``: the largest gap between baseline vertices (module docstring).
    Map ids are handed out in one fixed order (edges, then connectors, intersections,
    crosswalks), so the same network always gives the same map bytes.
    """
    import sumolib

    path = network_path(name)
    net = sumolib.net.readNet(str(path), withInternal=True)
    build = _IndexBuilder(net, baseline_spacing_m)
    build.edges(roadblock_margin_m)
    build.connectors()
    build.intersections(intersection_hull, intersection_margin_m)
    build.crosswalks()
    offset = net.getLocationOffset()
    layers = MapLayers(
        name=name,
        lanes=build.lanes,
        roadblocks=build.roadblocks,
        areas=build.areas,
        crs=_proj_parameter(path),
        origin_offset=(-float(offset[0]), -float(offset[1])),
    )
    return NetworkIndex(
        layers=layers,
        lane_of_sumo=build.lane_of_sumo,
        connector_of=build.connector_of,
        roadblock_of_edge=build.roadblock_of_edge,
        roadblock_connector_of=build.roadblock_connector_of,
        tl_links=build.traffic_lights(),
        passenger_edges=build.passenger_edges,
        pedestrian_edges=build.pedestrian_edges,
        edge_length=build.edge_length,
        edge_midpoint=build.edge_midpoint,
        junction_xy=build.junction_xy,
        turnarounds=build.turnarounds,
    )


def _proj_parameter(path: Path) -> str:
    """The net's ``<location projParameter=...>`` (its CRS), "" when it has none; read from the
    file, as sumolib keeps it only in a private field. The element comes first, so this stops
    after the file's first lines."""
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rb") as handle:
        for _, element in ElementTree.iterparse(handle, events=("start",)):
            if element.tag == "location":
                return element.get("projParameter", "")
            if element.tag in ("edge", "junction"):
                break
    return ""


class _IndexBuilder:
    """The state of one conversion: the id counter and the tables each stage fills in."""

    def __init__(self, net: Any, baseline_spacing_m: float = BASELINE_SPACING_M) -> None:
        self.net = net
        self.baseline_spacing_m = baseline_spacing_m
        self.ids = iter(range(1, 10**9))  # decimal string ids like nuPlan's integer fids
        self.lanes: dict[str, Lane] = {}
        self.roadblocks: dict[str, Roadblock] = {}
        self.areas: dict[str, Area] = {}
        self.lane_of_sumo: dict[str, str] = {}
        self.roadblock_of_edge: dict[str, str] = {}
        self.edge_length: dict[str, float] = {}
        self.edge_midpoint: dict[str, tuple[float, float]] = {}
        self.passenger_edges: list[str] = []
        self.pedestrian_edges: list[str] = []
        self.connector_of: dict[tuple[str, str], str] = {}
        self.turnarounds: set[str] = set()
        self.roadblock_connector_of: dict[tuple[str, str], str] = {}
        self.junction_parts: dict[str, list[Polygon]] = {}
        self.junction_xy: dict[str, tuple[float, float]] = {}
        self.normal_edges = sorted(
            (e for e in net.getEdges() if e.getFunction() == ""), key=lambda e: e.getID()
        )

    def next_id(self) -> str:
        return str(next(self.ids))

    # ---- roadblocks and lanes -----------------------------------------------------------------
    def edges(self, roadblock_margin_m: float) -> None:
        for edge in self.normal_edges:
            self.edge_length[edge.getID()] = edge.getLength()
            mid = LineString(edge.getLanes()[0].getShape()).interpolate(0.5, normalized=True)
            self.edge_midpoint[edge.getID()] = (mid.x, mid.y)
            if edge.allows("pedestrian") and not edge.allows("passenger"):
                self.pedestrian_edges.append(edge.getID())
            drive = [lane for lane in edge.getLanes() if lane.allows("passenger")]
            for lane in edge.getLanes():
                if (
                    lane.allows("pedestrian")
                    and not lane.allows("passenger")
                    and not lane.allows("bicycle")
                ):
                    shape = np.asarray(lane.getShape(), dtype=np.float64)
                    if len(shape) >= 2:
                        area_id = self.next_id()
                        self.areas[area_id] = Area(
                            area_id,
                            lane.getID(),
                            WALKWAY,
                            _ring(_lane_polygon(shape, lane.getWidth())),
                        )
            if drive:
                self._roadblock(edge, drive, roadblock_margin_m)

    def _roadblock(self, edge: Any, drive: list[Any], roadblock_margin_m: float) -> None:
        self.passenger_edges.append(edge.getID())
        roadblock_id = self.next_id()
        self.roadblock_of_edge[edge.getID()] = roadblock_id
        polys, lane_ids = [], []
        for lane in drive:
            shape = np.asarray(lane.getShape(), dtype=np.float64)
            poly = _lane_polygon(shape, lane.getWidth())
            lane_id = self.next_id()
            self.lane_of_sumo[lane.getID()] = lane_id
            self.lanes[lane_id] = Lane(
                id=lane_id,
                name=lane.getID(),
                layer=LANE,
                roadblock_id=roadblock_id,
                polygon=_ring(poly),
                centerline=densify_polyline(shape, self.baseline_spacing_m),
                speed_limit_mps=float(lane.getSpeed()),
                width=float(lane.getWidth()),
            )
            polys.append(poly)
            lane_ids.append(lane_id)
        # SUMO index 0 is the rightmost lane; neighbours for lane markings
        for right, left in zip(lane_ids[:-1], lane_ids[1:], strict=True):
            self.lanes[right].left_neighbor = left
            self.lanes[left].right_neighbor = right
        surface = _single_polygon(polys)
        if roadblock_margin_m > 0:
            surface = surface.buffer(roadblock_margin_m, join_style="mitre", mitre_limit=2.0)
        self.roadblocks[roadblock_id] = Roadblock(
            roadblock_id, edge.getID(), ROADBLOCK, _ring(surface), lane_ids
        )

    # ---- lane connectors and roadblock connectors ---------------------------------------------
    def connectors(self) -> None:
        rbc_parts: dict[str, list[Polygon]] = {}
        for edge in self.normal_edges:
            if edge.getID() not in self.roadblock_of_edge:
                continue
            for lane in edge.getLanes():
                if lane.getID() not in self.lane_of_sumo:
                    continue
                for conn in sorted(lane.getOutgoing(), key=lambda c: c.getToLane().getID()):
                    if conn.getToLane().getID() in self.lane_of_sumo:
                        rbc_id, poly = self._connector(edge, lane, conn)
                        rbc_parts.setdefault(rbc_id, []).append(poly)
        for rbc_id, parts in rbc_parts.items():
            self.roadblocks[rbc_id].polygon = _ring(_single_polygon(parts))

    def _connector_shape(self, lane: Any, conn: Any) -> tuple[np.ndarray, float, list[str]]:
        """Centerline, width and internal lane ids of one connection."""
        to_lane = conn.getToLane()
        shapes, via_ids = [], []
        via = conn.getViaLaneID()
        while via:  # an internal lane may chain into another one (internal junctions)
            internal = self.net.getLane(via)
            shapes.append(np.asarray(internal.getShape(), dtype=np.float64))
            via_ids.append(via)
            nxt = [c for c in internal.getOutgoing() if c.getViaLaneID()]
            via = nxt[0].getViaLaneID() if nxt else ""
        if shapes:
            shape = np.concatenate([shapes[0]] + [s[1:] for s in shapes[1:]])
            width = self.net.getLane(via_ids[0]).getWidth()
        else:
            shape = np.array([lane.getShape()[-1], to_lane.getShape()[0]], dtype=np.float64)
            width = lane.getWidth()
        if np.linalg.norm(shape[-1] - shape[0]) < MIN_CONNECTOR_LENGTH and len(shape) <= 2:
            heading = np.asarray(lane.getShape()[-1]) - np.asarray(lane.getShape()[-2])
            heading = heading / max(np.linalg.norm(heading), 1e-9)
            shape = np.array([shape[0], shape[0] + MIN_CONNECTOR_LENGTH * heading])
        return shape, width, via_ids

    def _roadblock_connector(self, edge: Any, to_edge: str) -> str:
        key = (edge.getID(), to_edge)
        if key not in self.roadblock_connector_of:
            rbc_id = self.next_id()
            self.roadblock_connector_of[key] = rbc_id
            self.roadblocks[rbc_id] = Roadblock(
                rbc_id,
                f"{edge.getID()}->{to_edge}",
                ROADBLOCK_CONNECTOR,
                np.zeros((0, 2)),
                [],
                incoming=[self.roadblock_of_edge[edge.getID()]],
                outgoing=[self.roadblock_of_edge[to_edge]],
                intersection_id=edge.getToNode().getID(),
            )
            self.roadblocks[self.roadblock_of_edge[edge.getID()]].outgoing.append(rbc_id)
            self.roadblocks[self.roadblock_of_edge[to_edge]].incoming.append(rbc_id)
        return self.roadblock_connector_of[key]

    def _connector(self, edge: Any, lane: Any, conn: Any) -> tuple[str, Polygon]:
        """One lane connector (and its roadblock connector, once per edge pair)."""
        to_lane = conn.getToLane()
        shape, width, via_ids = self._connector_shape(lane, conn)
        rbc_id = self._roadblock_connector(edge, to_lane.getEdge().getID())
        connector_id = self.next_id()
        poly = _lane_polygon(shape, width)
        from_id, to_id = self.lane_of_sumo[lane.getID()], self.lane_of_sumo[to_lane.getID()]
        self.lanes[connector_id] = Lane(
            id=connector_id,
            name=via_ids[0] if via_ids else f"{lane.getID()}->{to_lane.getID()}",
            layer=LANE_CONNECTOR,
            roadblock_id=rbc_id,
            polygon=_ring(poly),
            centerline=densify_polyline(shape, self.baseline_spacing_m),
            speed_limit_mps=float(min(lane.getSpeed(), to_lane.getSpeed())),
            width=float(width),
            incoming=[from_id],
            outgoing=[to_id],
        )
        self.lanes[from_id].outgoing.append(connector_id)
        self.lanes[to_id].incoming.append(connector_id)
        self.roadblocks[rbc_id].lane_ids.append(connector_id)
        self.connector_of[(lane.getID(), to_lane.getID())] = connector_id
        if conn.getDirection() == "t":
            self.turnarounds.add(connector_id)
        for via_id in via_ids:
            self.lane_of_sumo.setdefault(via_id, connector_id)
        junction = edge.getToNode()
        self.junction_parts.setdefault(junction.getID(), []).append(poly)
        self.junction_xy[connector_id] = tuple(np.asarray(junction.getCoord()[:2], dtype=float))
        return rbc_id, poly

    # ---- intersections: junction shape ∪ its connectors ---------------------------------------
    def intersections(self, intersection_hull: bool, intersection_margin_m: float) -> None:
        for junction in sorted(self.net.getNodes(), key=lambda n: n.getID()):
            parts = list(self.junction_parts.get(junction.getID(), []))
            shape = junction.getShape()
            if shape and len(shape) >= 3:
                jpoly = Polygon(np.asarray(shape)[:, :2]).buffer(0)
                if jpoly.area > 0.5 and parts:
                    parts.append(jpoly)
            if not parts:
                continue
            merged = shapely.union_all(parts)
            if intersection_hull:
                # a junction's drivable area is its whole box, corners included, as nuPlan's
                # intersection polygons are; SUMO's shape ∪ the turning strips leaves the swept
                # corners of a turning car outside (documented deviation, config switch)
                merged = merged.convex_hull
            if intersection_margin_m > 0:
                merged = merged.buffer(intersection_margin_m, join_style="round", quad_segs=4)
            for k, part in enumerate(_polygon_parts(merged)):
                area_id = self.next_id()
                area_name = junction.getID() if k == 0 else f"{junction.getID()}#{k}"
                self.areas[area_id] = Area(
                    area_id, area_name, INTERSECTION, _ring(Polygon(part.exterior))
                )

    def crosswalks(self) -> None:
        for edge in self.net.getEdges():
            if edge.getFunction() == "crossing":
                for lane in edge.getLanes():
                    shape = np.asarray(lane.getShape(), dtype=np.float64)
                    area_id = self.next_id()
                    self.areas[area_id] = Area(
                        area_id,
                        lane.getID(),
                        CROSSWALK,
                        _ring(_lane_polygon(shape, lane.getWidth())),
                    )

    # ---- traffic lights: link index → connectors ----------------------------------------------
    def traffic_lights(self) -> dict[str, list[list[str]]]:
        tl_links: dict[str, list[list[str]]] = {}
        for tls in self.net.getTrafficLights():
            links: dict[int, list[str]] = {}
            for in_lane, out_lane, index in tls.getConnections():
                cid = self.connector_of.get((in_lane.getID(), out_lane.getID()))
                if cid is not None:
                    links.setdefault(index, []).append(cid)
            if links:
                size = max(links) + 1
                tl_links[tls.getID()] = [links.get(i, []) for i in range(size)]
        return tl_links
