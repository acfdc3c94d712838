"""Spatially disjoint train / val / test regions of each network.

Each network is cut into square cells, and the cells are dealt out to the splits per network by
road length so that each split gets its share (``fractions``) of that network's road km. A deal
goes through the cells in a hashed order of (network, cell) and gives each cell to the split
furthest below its share of the km dealt so far (largest deficit). Of ``ORDERS`` such hashed
orders the one whose deal is closest to the shares, of road km and of traffic lights, is kept, one
that leaves no split without road first: so every network with at least three road cells has road in all three splits, even a small
one (fkk_in: four cells at 400 m, one of them 71 % of its 1.5 km; its val cell, 0.14 km of short
streets, yields no scenes, so val shards planned on it fill up from the other networks), and the
assignment never depends on the build seed. A roadblock belongs to the cell of its first lane's midpoint, a junction's
connectors to the junction's cell. A scene belongs to a split only if every lane its ego occupies
over the whole window (−1.5 … 5.0 s) belongs to that split, so a test ego never drives a street a
training ego drove.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from drift.data.geometry import polyline_arc_length
from drift.data.map import LANE, MapLayers

SPLITS = ("train", "val", "test")
ORDERS = 64  # hashed cell orders tried per network: enough to find a close deal for 4–20 cells


def _cell_order(network: str, attempt: int, cell: tuple[int, int]) -> bytes:
    return hashlib.sha256(f"region|{network}|{attempt}|{cell[0]}|{cell[1]}".encode()).digest()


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
    signals: dict[str, list[list[str]]] | None = None,
) -> Regions:
    """``signals``: traffic light → its links' connector ids (NetworkIndex.tl_links)."""
    regions = Regions(cell_size, {}, {})
    anchor_cell: dict[str, tuple[int, int]] = {}
    # road length per cell: a street counts once, whatever its lanes (the km a shard's network
    # is drawn by, source.plan); a cell with junction connectors only holds 0
    km: dict[tuple[int, int], float] = {}
    for roadblock in layers.roadblocks.values():
        if not roadblock.lane_ids:
            continue
        first = layers.lanes[roadblock.lane_ids[0]]
        if first.layer == LANE:
            cell = regions.cell_of(_midpoint(first.centerline))
            km[cell] = km.get(cell, 0.0) + float(polyline_arc_length(first.centerline)[-1])
        else:
            cell = regions.cell_of(np.asarray(junction_xy.get(first.id, first.centerline[0])))
            km.setdefault(cell, 0.0)
        for lane_id in roadblock.lane_ids:  # a street is not split lengthwise
            anchor_cell[lane_id] = cell
    lights: dict[tuple[int, int], int] = {}  # traffic lights per cell (at their junction's cell)
    for links in (signals or {}).values():
        for cell in {anchor_cell[c] for link in links for c in link if c in anchor_cell}:
            lights[cell] = lights.get(cell, 0) + 1
    regions.cells = deal_cells(layers.name, km, fractions, lights)
    regions.lanes = {lane_id: regions.cells[cell] for lane_id, cell in anchor_cell.items()}
    return regions


def _deal(order: list[tuple[int, int]], km: dict, shares: np.ndarray) -> dict[tuple[int, int], int]:
    """Each cell, in ``order``, to the split furthest below its share of the km dealt so far."""
    held, dealt, split_of = np.zeros(len(shares)), 0.0, {}
    for cell in order:
        dealt += km[cell]
        split = int(np.argmax(shares * dealt - held))  # ties: the first split (train)
        split_of[cell] = split
        held[split] += km[cell]
    return split_of


def _deal_error(split_of: dict, km: dict, lights: dict, shares: np.ndarray) -> tuple[int, float]:
    """(splits without road, largest relative error of a split's km share + largest error of a
    split's share of the traffic lights): lower is better. The lights' error is absolute, not
    relative: a network with one or two lights cannot give every split its share of them."""
    road, signals = np.zeros(len(shares)), np.zeros(len(shares))
    for cell, split in split_of.items():
        road[split] += km[cell]
        signals[split] += lights.get(cell, 0)
    road_error = np.max(np.abs(road / max(road.sum(), 1e-12) - shares) / shares)
    light_error = np.max(np.abs(signals / signals.sum() - shares)) if signals.sum() else 0.0
    return int(np.sum(road <= 0)), float(road_error + light_error)


def deal_cells(
    network: str,
    km: dict[tuple[int, int], float],
    fractions: tuple[float, float, float],
    lights: dict[tuple[int, int], int] | None = None,
) -> dict[tuple[int, int], str]:
    """The split of every cell (``km``: road length per cell, 0 for a cell with connectors only;
    ``lights``: traffic lights per cell): the largest-deficit deal of the first of ``ORDERS``
    hashed cell orders that leaves the fewest splits without road and is then closest to
    ``fractions`` of the network's road km and traffic lights (DRT: 14 lights, 5 in one cell)."""
    shares = np.asarray(fractions, dtype=float) / np.sum(fractions)
    best, best_error = {}, (len(SPLITS) + 1, np.inf)
    for attempt in range(ORDERS):
        order = sorted(km, key=lambda cell: _cell_order(network, attempt, cell))
        split_of = _deal(order, km, shares)
        error = _deal_error(split_of, km, lights or {}, shares)
        if error < best_error:  # strict: the first order wins a tie, so the deal is fixed
            best, best_error = split_of, error
    return {cell: SPLITS[split] for cell, split in best.items()}
