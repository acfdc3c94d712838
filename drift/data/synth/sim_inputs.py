"""What one simulation of the `synth` source takes: a network's index and split regions, the
split's edges and walkways, the demand (build_shard and the closed loop's re-simulation,
drift/closed_loop/provenance.py, both take them from here, so a scene re-simulates bit for bit)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from drift.data.synth.demand import DemandConfig
from drift.data.synth.regions import Regions, build_regions
from drift.data.synth.simulate import SimLog, simulate
from drift.data.synth.sumo_map import BASELINE_SPACING_M, NetworkIndex, build_network_index


@lru_cache(maxsize=8)
def network_index(name: str, baseline_spacing_m: float = BASELINE_SPACING_M) -> NetworkIndex:
    return build_network_index(name, baseline_spacing_m=baseline_spacing_m)


def baseline_spacing(synth: dict) -> float:
    """The build's ``baseline_spacing_m``; a build.json from before the key kept SUMO's own
    vertices (0)."""
    return float(synth.get("baseline_spacing_m", 0.0))


@lru_cache(maxsize=32)
def network_regions(name: str, cell: float, fractions: tuple[float, float, float]) -> Regions:
    ix = network_index(name)
    return build_regions(ix.layers, ix.junction_xy, cell, fractions, ix.tl_links)


def region_edges(name: str, split: str, synth: dict) -> list[str]:
    ix = network_index(name)
    regions = network_regions(name, synth["region_cell_m"], tuple(synth["split_fractions"]))
    return [
        e
        for e, rb in ix.roadblock_of_edge.items()
        if regions.lanes[ix.layers.roadblocks[rb].lane_ids[0]] == split
    ]


@dataclass(frozen=True)
class SimInputs:
    """What simulate() takes besides the network and seed, for one network and split.

    build_shard and the closed loop's re-simulation (drift/closed_loop/provenance.py) both take
    it from simulation_inputs(), so a scene's log re-simulates bit for bit from build.json."""

    index: NetworkIndex
    regions: Regions
    edges: list[str]  # the split's passenger edges: trips start and end here
    walk: list[str]  # the split's sidewalks: walkers start and end here
    first_lane: dict[str, str]  # SUMO edge → its first map lane
    demand: DemandConfig
    warmup_s: float

    def simulate(self, network: str, seed: int, stop_s: float | None = None) -> SimLog:
        """The simulation of ``network`` with ``seed``, recorded up to ``stop_s`` (None: all)."""
        ix = self.index
        return simulate(
            network,
            seed,
            self.edges,
            ix.passenger_edges,
            self.walk,
            ix.edge_length,
            self.first_lane,
            self.demand,
            self.warmup_s,
            stop_s,
        )


def simulation_inputs(network: str, split: str, synth: dict) -> SimInputs:
    """A network's index, regions, the split's edges, its walkways (walkers start and end on
    sidewalks inside the split's region), the first lane of every edge and the demand."""
    ix = network_index(network, baseline_spacing(synth))
    regions = network_regions(network, synth["region_cell_m"], tuple(synth["split_fractions"]))
    edges = region_edges(network, split, synth)
    walk = [
        e
        for e in ix.pedestrian_edges
        if regions.point_split(np.asarray(ix.edge_midpoint[e])) == split
    ]
    first_lane = {
        e: ix.layers.lanes[ix.layers.roadblocks[ix.roadblock_of_edge[e]].lane_ids[0]].name
        for e in ix.roadblock_of_edge
    }
    demand = DemandConfig(
        duration_s=synth["sim_duration_s"],
        trips_per_km_hour=synth["trips_per_km_hour"],
        through_fraction=synth["through_fraction"],
        stop_probability=synth["stop_probability"],
        pedestrians_per_km_hour=synth["pedestrians_per_km_hour"] if walk else 0.0,
    )
    return SimInputs(ix, regions, edges, walk, first_lane, demand, synth["warmup_s"])
