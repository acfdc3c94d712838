"""Map baselines as dense as nuPlan's: NAVSIM's route correction reads the nearest baseline
vertex (navsim.md §3.14 step 1), which SUMO's two-point straight lanes put far from a mid-lane
ego (drift/data/synth/sumo_map.py, "Baseline paths")."""

from __future__ import annotations

import numpy as np
import pytest

from drift.data.geometry import densify_polyline, polyline_arc_length, polyline_headings
from drift.data.map import LANE
from drift.data.synth.sim_inputs import baseline_spacing, network_index
from drift.data.synth.sumo_map import BASELINE_SPACING_M
from drift.registry import SOURCES
from drift.scoring.reference.route_correction import correct_route, route_start

NETWORKS = ("DRT", "A10KW", "bs3d", "fkk_in")


@pytest.mark.parametrize("spacing", [0.25, 1.0, 3.0])
def test_densify_keeps_vertices_shape_and_headings(spacing: float) -> None:
    line = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 0.5], [4.0, 8.0]])
    dense = densify_polyline(line, spacing)
    gaps = np.linalg.norm(np.diff(dense, axis=0), axis=1)
    assert gaps.max() <= spacing + 1e-9 and gaps.min() > 0
    # every vertex of the line is kept, in order, and the length is the same
    kept = [int(np.flatnonzero(np.all(np.isclose(dense, p), axis=1))[0]) for p in line]
    assert kept == sorted(kept) and kept[0] == 0 and kept[-1] == len(dense) - 1
    assert polyline_arc_length(dense)[-1] == pytest.approx(polyline_arc_length(line)[-1])
    # a vertex's heading is its segment's (navsim.md §2: atan2 toward the next vertex)
    heads = polyline_headings(dense)
    for k, i in enumerate(kept[:-1]):
        assert heads[i] == pytest.approx(polyline_headings(line)[k])
    assert np.array_equal(densify_polyline(line, 0.0), line)


@pytest.mark.parametrize("name", NETWORKS)
def test_network_baselines_have_a_vertex_every_spacing(name: str) -> None:
    dense, sparse = network_index(name).layers, network_index(name, 0.0).layers
    assert dense.lanes.keys() == sparse.lanes.keys()
    for lane_id, lane in dense.lanes.items():
        gaps = np.linalg.norm(np.diff(lane.centerline, axis=0), axis=1)
        assert gaps.max() <= BASELINE_SPACING_M + 1e-9, lane_id
        raw = sparse.lanes[lane_id]
        assert np.array_equal(lane.polygon, raw.polygon)  # polygons come from SUMO's shape
        assert polyline_arc_length(lane.centerline)[-1] == pytest.approx(
            polyline_arc_length(raw.centerline)[-1]
        )


def test_synth_source_writes_the_maps_its_build_asks_for() -> None:
    source = SOURCES.create("synth")
    dense = source.map_layers("fkk_in", {"baseline_spacing_m": 1.0})
    raw = source.map_layers("fkk_in", {"baseline_spacing_m": 0.0})
    assert sum(len(x.centerline) for x in dense.lanes.values()) > 2 * sum(
        len(x.centerline) for x in raw.lanes.values()
    )
    # a build.json from before the key: its maps kept SUMO's own vertices
    assert baseline_spacing({}) == 0.0 and baseline_spacing({"baseline_spacing_m": 0.5}) == 0.5


def _mid_lane_cases(layers, count: int) -> list[tuple[np.ndarray, list[str]]]:
    """An ego at the middle of long two-vertex SUMO lanes, heading along, with the lane's
    roadblock and the next two blocks as its route."""
    cases = []
    for lane in layers.lanes.values():
        if lane.layer != LANE or len(lane.centerline) != 2:
            continue
        a, b = lane.centerline
        if np.linalg.norm(b - a) < 14.0:  # the middle is > 7 m from either vertex
            continue
        block = layers.roadblocks[lane.roadblock_id]
        nxt = [o for o in block.outgoing if o in layers.roadblocks]
        if not nxt or not layers.roadblocks[nxt[0]].outgoing:
            continue
        route = [block.id, nxt[0], layers.roadblocks[nxt[0]].outgoing[0]]
        mid = (a + b) / 2
        cases.append((np.array([*mid, np.arctan2(*(b - a)[::-1])]), route))
        if len(cases) == count:
            break
    return cases


def test_route_correction_keeps_a_mid_lane_ego_on_its_route() -> None:
    sparse = network_index("DRT", 0.0).layers
    dense = network_index("DRT").layers
    cases = _mid_lane_cases(sparse, 10**6)
    assert len(cases) > 100
    for pose, route in cases:
        _, start, _ = route_start(dense, pose, route)
        assert start == route[0]
        assert correct_route(dense, pose, route)[: len(route)] == route
    # SUMO's own vertices: where another roadblock has a vertex within 3 m, the ego is judged
    # off its route and the route re-linked through a detour (the defect this fixes)
    judged_off = [route_start(sparse, pose, route)[1] != route[0] for pose, route in cases]
    assert sum(judged_off) >= 1
