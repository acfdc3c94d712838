"""Spatially disjoint train / val / test regions of each network.

Each network is cut into square cells. The cells that hold road are put in a fixed hashed
order of (network, cell) and dealt out by road length: the first ``fractions[0]`` of the road
km go to train, the next to val, the rest to test. So every large network has all three splits,
and the assignment never depends on the build seed. A roadblock belongs to the cell of its
first lane's midpoint, a junction's connectors to the junction's cell. A scene belongs to a split
only if every lane its ego occupies over the whole window (−1.5 … 5.0 s) belongs to that split,
so a test ego never drives a street a training ego drove.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from drift.data.geometry import polyline_arc_length
from drift.data.map import LANE, MapLayers

SPLITS = ("train", "val", "test")


def _cell_order(network: str, cell: tuple[int, int]) -> bytes:
    return hashlib.sha256(f"region|{network}|{cell[0]}|{cell[1]}".encode()).digest()


def _midpoint(line: np.ndarray) -> np.ndarray:
    s = polyline_arc_length(line)
    half = s[-1] / 2
    k = int(np.searchsorted(s, half).clip(1, len(s) - 1))
    t = (half - s[k - 1]) / max(s[k] - s[k - 1], 1e-9)
    return line[k - 1] + t * (line[k] - line[k - 1])


@dataclass
class Regions:
    """The split of every lane and of every cell of one network."""

    cell_size: float
    cells: dict[tuple[int, int], str]
    lanes: dict[str, str]

    def cell_of(self, xy: np.ndarray) -> tuple[int, int]:
        return int(np.floor(xy[0] / self.cell_size)), int(np.floor(xy[1] / self.cell_size))

    def point_split(self, xy: np.ndarray) -> str:
        """Split owning a point; "" for a cell without road."""
        return self.cells.get(self.cell_of(xy), "")


def build_regions(
    layers: MapLayers,
    junction_xy: dict[str, tuple[float, float]],
    cell_size: float,
    fractions: tuple[float, float, float],
) -> Regions:
    regions = Regions(cell_size, {}, {})
    anchor_cell: dict[str, tuple[int, int]] = {}
    for roadblock in layers.roadblocks.values():
        if not roadblock.lane_ids:
            continue
        first = layers.lanes[roadblock.lane_ids[0]]
        if first.layer == LANE:
            cell = regions.cell_of(_midpoint(first.centerline))
        else:
            cell = regions.cell_of(np.asarray(junction_xy.get(first.id, first.centerline[0])))
        for lane_id in roadblock.lane_ids:  # a street is not split lengthwise
            anchor_cell[lane_id] = cell
    km: dict[tuple[int, int], float] = {}
    for lane_id, cell in anchor_cell.items():
        if layers.lanes[lane_id].layer == LANE:
            km[cell] = km.get(cell, 0.0) + float(
                polyline_arc_length(layers.lanes[lane_id].centerline)[-1]
            )
    for cell in anchor_cell.values():
        km.setdefault(cell, 0.0)
    order = sorted(km, key=lambda c: _cell_order(layers.name, c))
    total = sum(km.values()) or 1.0
    bounds = np.cumsum(fractions) / np.sum(fractions)
    done = 0.0
    for cell in order:
        position = (done + km[cell] / 2) / total  # a cell goes where its middle falls
        regions.cells[cell] = SPLITS[
            int(np.searchsorted(bounds, position, side="right").clip(0, 2))
        ]
        done += km[cell]
    regions.lanes = {lane_id: regions.cells[cell] for lane_id, cell in anchor_cell.items()}
    return regions
