"""Random, seeded SUMO demand for one shard: vehicle types, trips, stops and pedestrians."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from drift.data.scene import EGO_HEIGHT, EGO_LENGTH, EGO_WIDTH

EGO_TYPE = "ego_pacifica"


@dataclass(frozen=True)
class VehicleType:
    id: str
    vclass: str
    length: float
    width: float
    height: float
    probability: float
    speed_factor: str  # SUMO distribution spec: varied speed factors
    # comfortable human limits: SUMO's defaults (2.6 / 4.5 m/s²) exceed NAVSIM's comfort bounds
    # (−4.05 < a < 2.40, navsim.md §3.12), which no careful driver does in everyday traffic
    accel: float = 2.0
    decel: float = 3.5
    color: str = "1,1,0"


# The ego type is the NAVSIM Pacifica (navsim.md §3.3), so the scorer's footprint is the
# simulated vehicle's; every other type varies size and speed.
VEHICLE_TYPES = (
    VehicleType(
        EGO_TYPE, "passenger", EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT, 0.40, "normc(1.0,0.12,0.6,1.3)"
    ),
    VehicleType("car_small", "passenger", 3.7, 1.65, 1.5, 0.14, "normc(1.0,0.12,0.6,1.3)"),
    VehicleType("car", "passenger", 4.5, 1.8, 1.45, 0.18, "normc(1.0,0.12,0.6,1.3)"),
    VehicleType("suv", "passenger", 4.9, 1.95, 1.75, 0.10, "normc(1.0,0.10,0.6,1.3)"),
    VehicleType("van", "delivery", 5.9, 2.05, 2.5, 0.08, "normc(0.9,0.10,0.6,1.2)", 1.8, 3.5),
    VehicleType("truck", "truck", 9.5, 2.5, 3.4, 0.06, "normc(0.85,0.08,0.6,1.1)", 1.3, 3.5),
    VehicleType("bus", "bus", 12.0, 2.55, 3.1, 0.04, "normc(0.85,0.08,0.6,1.1)", 1.2, 3.5),
)
TYPE_BY_ID = {t.id: t for t in VEHICLE_TYPES}


@dataclass(frozen=True)
class DemandConfig:
    duration_s: float
    trips_per_km_hour: float  # departures per km of in-region road per hour
    through_fraction: float  # trips from / to anywhere in the network (oncoming, crossing traffic)
    stop_probability: float  # some vehicles stop on the lane for a while (stopped vehicles ahead)
    pedestrians_per_km_hour: float


def write_demand(
    out_dir: Path,
    rng: np.random.Generator,
    region_edges: list[str],
    all_edges: list[str],
    walk_edges: list[str],
    edge_length: dict[str, float],
    first_lane: dict[str, str],
    config: DemandConfig,
) -> list[Path]:
    """Write vtypes + trips (+ persons) route files; returns their paths."""
    region_km = sum(edge_length[e] for e in region_edges) / 1000
    n_trips = max(20, int(config.trips_per_km_hour * region_km * config.duration_s / 3600))
    departs = np.sort(rng.uniform(0, config.duration_s, n_trips))
    lines = ["<routes>"]
    for t in VEHICLE_TYPES:
        lines.append(
            f'  <vType id="{t.id}" vClass="{t.vclass}" length="{t.length}" width="{t.width}" '
            f'height="{t.height}" minGap="2.0" accel="{t.accel}" decel="{t.decel}" sigma="0.4" '
            f'speedFactor="{t.speed_factor}" laneChangeModel="SL2015" latAlignment="center" '
            f'lcSublane="1.0" maxSpeedLat="1.2"/>'
        )
    probabilities = np.array([t.probability for t in VEHICLE_TYPES])
    type_choice = rng.choice(
        len(VEHICLE_TYPES), size=n_trips, p=probabilities / probabilities.sum()
    )
    region = np.array(region_edges)
    anywhere = np.array(all_edges)
    for i in range(n_trips):
        through = rng.random() < config.through_fraction
        src = rng.choice(anywhere if through and rng.random() < 0.5 else region)
        dst = rng.choice(anywhere if through and src in region else region)
        if src == dst:
            continue
        vtype = VEHICLE_TYPES[type_choice[i]]
        attrs = (
            f'id="v{i}" type="{vtype.id}" depart="{departs[i]:.1f}" from={quoteattr(str(src))} '
            f'to={quoteattr(str(dst))} departLane="best" departSpeed="max" departPos="random"'
        )
        length = edge_length[str(src)]
        if rng.random() < config.stop_probability and length > 40 and str(src) in first_lane:
            # a stopped vehicle on the lane (delivery, pick-up): others queue or pass it
            end_pos = rng.uniform(0.5, 0.9) * length
            duration = rng.uniform(20, 90)
            attrs = attrs.replace('departPos="random"', 'departPos="0"')
            lines.append(f"  <trip {attrs}>")
            lines.append(
                f'    <stop lane={quoteattr(first_lane[str(src)])} endPos="{end_pos:.1f}" '
                f'duration="{duration:.0f}"/>'
            )
            lines.append("  </trip>")
        else:
            lines.append(f"  <trip {attrs}/>")
    lines.append("</routes>")
    trips = out_dir / "trips.rou.xml"
    trips.write_text("\n".join(lines) + "\n")
    files = [trips]
    if walk_edges and config.pedestrians_per_km_hour > 0:
        n_people = int(config.pedestrians_per_km_hour * region_km * config.duration_s / 3600)
        people = ["<routes>"]
        walk = np.array(walk_edges)
        for i, depart in enumerate(np.sort(rng.uniform(0, config.duration_s, n_people))):
            a, b = rng.choice(walk, size=2, replace=False)
            people.append(
                f'  <person id="p{i}" depart="{depart:.1f}"><walk from={quoteattr(str(a))} '
                f"to={quoteattr(str(b))}/></person>"
            )
        people.append("</routes>")
        persons = out_dir / "persons.rou.xml"
        persons.write_text("\n".join(people) + "\n")
        files.append(persons)
    return files
