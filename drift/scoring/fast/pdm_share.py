"""PDM-Closed's map work shared between the scenes on one map (the windows of one ego run above
all): drivable-map polygons, the corrected route and the Dijkstra centerline.

A curated build cuts several scenes (windows 0.5 s apart) out of one ego run: their drivable
maps overlap, their route roadblocks are the same while the ego stays on one edge, and so are
the route correction's BFS bridges, loop cut and Dijkstra centerline once the starting roadblock
and lane are. :class:`MapShare` keeps what depends only on the map and those ids, keyed by them,
so every scene gets exactly what the reference computes for it
(:func:`drift.scoring.reference.route_correction.correct_route`,
:func:`drift.scoring.reference.pdm_path.discrete_centerline`, ``DrivableMap.build``); what
depends on the ego pose itself (the starting roadblock and lane, the 100 m patch) is computed
per scene. One MapShare per MapLayers object (:func:`map_share`, the last few maps).
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

import numpy as np
import shapely
from shapely import STRtree
from shapely.geometry import Polygon

from drift.data.map import MapLayers
from drift.scoring.metric_cache import drivable_map
from drift.scoring.reference.pdm_path import (
    MAP_RADIUS_M,
    DrivableMap,
    discrete_centerline,
    ego_centre,
)
from drift.scoring.reference.route_correction import fixed_route, route_start

MAP_SHARES = 8  # maps kept (a build touches a handful of networks)
MEMO_ENTRIES = 4096  # routes / centerlines kept per map (a shard's runs use a few hundred)


class MapShare:
    """One map's PDM-Closed work that scenes share (see the module docstring)."""

    def __init__(self, layers: MapLayers) -> None:
        self.layers = layers
        self._polygons: dict[tuple[str, str], Any] = {}
        self._routes: OrderedDict[tuple, list[str]] = OrderedDict()
        self._centerlines: OrderedDict[tuple, tuple[np.ndarray, list[str]]] = OrderedDict()

    def drivable_map(self, ego_state: np.ndarray) -> DrivableMap:
        """``DrivableMap.build`` with the map's polygons reused (same ids, order, tree)."""
        ids, types, rings = drivable_map(self.layers, ego_centre(ego_state), MAP_RADIUS_M)
        keys = list(zip(types, ids, strict=True))
        for key, ring in zip(keys, rings, strict=True):
            if key not in self._polygons:
                polygon = Polygon(ring)
                shapely.prepare(polygon)  # faster predicates, the same answers
                self._polygons[key] = polygon
        geometries = np.array([self._polygons[key] for key in keys], dtype=object)
        return DrivableMap(ids, types, rings, geometries, STRtree(geometries, node_capacity=10))

    def correct_route(self, ego_state: np.ndarray, route_roadblock_ids: list[str]) -> list[str]:
        """``correct_route`` (navsim.md §3.14 step 1): the starting roadblock and its candidates
        from the rear axle, the three fixes from (route, start, candidates), remembered."""
        ids, start, candidate_ids = route_start(self.layers, ego_state, route_roadblock_ids)
        key = (tuple(ids), start, tuple(candidate_ids))
        if key not in self._routes:
            self._routes[key] = fixed_route(self.layers, ids, start, candidate_ids)
            _trim(self._routes)
        return list(self._routes[key])

    def centerline(
        self, route_ids: list[str], route_lanes: list[str], start: str
    ) -> tuple[np.ndarray, list[str]]:
        """``discrete_centerline`` (Dijkstra over the route lanes from the starting lane),
        remembered per (route, starting lane)."""
        key = (tuple(route_ids), start)
        if key not in self._centerlines:
            self._centerlines[key] = discrete_centerline(self.layers, route_ids, route_lanes, start)
            _trim(self._centerlines)
        discrete, lanes = self._centerlines[key]
        return discrete.copy(), list(lanes)


def _trim(memo: OrderedDict) -> None:
    while len(memo) > MEMO_ENTRIES:
        memo.popitem(last=False)


_SHARES: OrderedDict[int, MapShare] = OrderedDict()


def map_share(layers: MapLayers) -> MapShare:
    """The :class:`MapShare` of this MapLayers object (the last MAP_SHARES maps are kept)."""
    share = _SHARES.get(id(layers))
    if share is None or share.layers is not layers:
        share = MapShare(layers)
        _SHARES[id(layers)] = share
        while len(_SHARES) > MAP_SHARES:
            _SHARES.popitem(last=False)
    _SHARES.move_to_end(id(layers))
    return share


__all__ = ["MapShare", "map_share"]
