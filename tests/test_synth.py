"""The embedded benchmark on real SUMO runs: map layers, frames, routes, commands, regions."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Point, Polygon

from drift.data.cache import SceneCache
from drift.data.geometry import global_to_local, wrap_angle
from drift.data.map import (
    LANE,
    LANE_CONNECTOR,
    ROADBLOCK,
    ROADBLOCK_CONNECTOR,
    Lane,
    MapLayers,
    Roadblock,
)
from drift.data.route import driving_command, route_centerline
from drift.data.scene import CURRENT_FRAME, CURRENT_STATE, NUM_FRAMES, NUM_STATES
from drift.data.synth.networks import NETWORKS
from drift.data.synth.regions import SPLITS, deal_cells
from drift.data.synth.sim_inputs import network_index, network_regions, region_edges
from drift.errors import ConfigError
from tests.conftest import tiny_synth_config

CACHES = ["tiny_cache", "drt_cache"]


@pytest.fixture(params=CACHES)
def cache(request: pytest.FixtureRequest) -> SceneCache:
    return request.getfixturevalue(request.param)


@pytest.mark.parametrize("name", sorted(NETWORKS))
def test_network_lanes_inside_roadblocks_and_connected(name: str) -> None:
    layers = network_index(name).layers
    lanes = layers.lanes_of(LANE)
    connectors = layers.lanes_of(LANE_CONNECTOR)
    assert lanes and connectors
    for lane in lanes[:300]:
        block = Polygon(layers.roadblocks[lane.roadblock_id].polygon).buffer(0.05)
        assert (
            Polygon(lane.polygon).difference(block).area < 0.01 * Polygon(lane.polygon).area + 0.05
        )
    for connector in connectors:
        (src,), (dst,) = connector.incoming, connector.outgoing
        assert (
            connector.id in layers.lanes[src].outgoing
            and connector.id in layers.lanes[dst].incoming
        )
        # the connector starts where its incoming lane ends (baseline continuity)
        assert np.linalg.norm(connector.centerline[0] - layers.lanes[src].centerline[-1]) < 1.0
        assert layers.roadblocks[connector.roadblock_id].layer == ROADBLOCK_CONNECTOR


def test_scene_lanes_inside_the_drivable_area(cache: SceneCache) -> None:
    for scene in list(cache)[::3]:
        patch = cache.map_patch(scene)
        drivable = patch.drivable_area().buffer(0.1)
        for lane in patch.lanes.values():
            poly = Polygon(lane.polygon)
            assert poly.difference(drivable).area <= 0.02 * poly.area + 0.1, (
                scene.token,
                lane.name,
            )


def test_frame_conventions(cache: SceneCache) -> None:
    for scene in cache:
        history = scene.history_poses()
        assert history.shape == (4, 3) and history.dtype == np.float32
        np.testing.assert_allclose(
            history[CURRENT_FRAME], 0.0, atol=1e-5
        )  # ego at origin, heading 0
        assert scene.ego_poses.shape == (NUM_FRAMES, 3) and scene.ego_states.shape == (
            NUM_STATES,
            7,
        )
        np.testing.assert_allclose(scene.ego_states[CURRENT_STATE, :3], scene.ego_pose)
        human = scene.human_trajectory()
        assert human.shape == (8, 3)
        # headings agree with the motion: x forward when driving, heading ≈ direction of travel
        states = global_to_local(scene.ego_states[:, :3], scene.ego_pose)
        step = np.diff(states[:, :2], axis=0)
        moving = np.linalg.norm(step, axis=1) > 0.3  # > 3 m/s
        travel = np.arctan2(step[moving, 1], step[moving, 0])
        middle = (states[:-1, 2] + 0.5 * wrap_angle(np.diff(states[:, 2])))[moving]
        assert np.all(np.abs(wrap_angle(travel - middle)) < 0.25), scene.token
        if scene.ego_speed > 3:
            assert human[0, 0] > 0  # moving forward along +x
        # ego status in the vehicle frame: vx ≈ speed
        assert scene.ego_velocity[CURRENT_FRAME, 0] >= -0.01


def test_route_connected_and_centerline_through_the_ego(cache: SceneCache) -> None:
    distances = []
    for scene in cache:
        layers = cache.map(scene.map_name)
        blocks = scene.route_roadblock_ids
        assert len(blocks) >= 2
        for a, b in zip(blocks[:-1], blocks[1:], strict=True):
            assert b in layers.roadblocks[a].outgoing, (scene.token, a, b)
        assert set(scene.route_lane_ids) <= set(layers.lanes)
        line = LineString(scene.route_centerline[:, :2])
        distances.append(line.distance(Point(scene.ego_pose[:2])))
        assert line.length > 20
    distances = np.asarray(distances)
    assert np.percentile(distances, 90) < 1.5, distances  # a lane is ≈ 3.2 m wide
    assert (
        distances.max() < 4.2
    )  # SUMO's lane is the front bumper's: at most one wheelbase + overhang off


def test_human_drives_on_its_route_lanes(cache: SceneCache) -> None:
    for scene in cache:
        layers = cache.map(scene.map_name)
        route = shapely.union_all(
            [Polygon(layers.lanes[lid].polygon) for lid in scene.route_lane_ids]
        ).buffer(1.0)
        future = scene.ego_states[CURRENT_STATE : CURRENT_STATE + 41, :2]
        inside = np.mean([route.contains(Point(p)) for p in future])
        assert inside >= 0.95, (scene.token, inside)


def test_agents_and_lights_well_formed(cache: SceneCache) -> None:
    for scene in cache:
        m = len(scene.agent_frame)
        assert scene.agent_box.shape == (m, 6) and scene.agent_velocity.shape == (m, 2)
        assert np.all(scene.agent_track < len(scene.agent_tokens))
        assert all(len(t) == 16 for t in scene.agent_tokens)
        assert scene.tl_state.shape == (NUM_STATES, len(scene.tl_connector_ids))
        for f in range(NUM_FRAMES):
            _, _, _, tracks = scene.agents_at(f)
            assert len(set(tracks.tolist())) == len(tracks)  # one box per track and frame
        # no agent box overlaps the ego at t = 0 (SUMO has no collisions between lanes' vehicles)
        boxes, _, _, _ = scene.agents_at(CURRENT_FRAME)
        assert all(np.hypot(*(b[:2] - scene.ego_pose[:2])) > 1.0 for b in boxes)


def test_predecessor_is_the_same_ego_half_a_second_earlier(cache: SceneCache) -> None:
    linked = [s for s in cache if s.predecessor_token]
    assert linked
    for scene in linked:
        previous = cache.scene(scene.predecessor_token)
        assert scene.timestamp_us - previous.timestamp_us == 500_000
        np.testing.assert_allclose(previous.ego_poses[CURRENT_FRAME + 1], scene.ego_pose, atol=1e-9)


def test_drt_scenes_have_lights_and_traffic(drt_cache: SceneCache) -> None:
    scenes = list(drt_cache)
    assert any(len(s.tl_connector_ids) for s in scenes)
    assert np.mean([len(s.agent_tokens) for s in scenes]) > 3
    assert any(bool(s.red_connectors(CURRENT_STATE)) for s in scenes) or any(
        (s.tl_state == 2).any() for s in scenes
    )


@pytest.mark.parametrize("name", ["DRT", "bs3d"])
def test_regions_are_disjoint_by_roadblock(name: str) -> None:
    synth = tiny_synth_config()
    regions = network_regions(name, synth["region_cell_m"], tuple(synth["split_fractions"])).lanes
    layers = network_index(name).layers
    for block in layers.roadblocks.values():
        if block.layer == ROADBLOCK:
            assert len({regions[lane] for lane in block.lane_ids}) == 1  # a street is never split
    assert set(regions.values()) == set(SPLITS)  # every large network has all three splits


@pytest.mark.parametrize("name", sorted(NETWORKS))
def test_every_network_has_its_share_of_road_in_every_split(name: str) -> None:
    # each split holds its fraction of each network's road km, even of small fkk_in (1.5 km)
    synth = tiny_synth_config(networks=[name])
    ix = network_index(name)
    km = np.array([sum(ix.edge_length[e] for e in region_edges(name, s, synth)) for s in SPLITS])
    shares = np.asarray(synth["split_fractions"]) / np.sum(synth["split_fractions"])
    assert np.all(km > 0), dict(zip(SPLITS, km, strict=True))
    np.testing.assert_allclose(km / km.sum(), shares, atol=0.03)


def test_traffic_lights_are_dealt_with_the_road() -> None:
    # DRT's 14 lights (5 in one cell): a deal by road km alone left its test split without any
    synth = tiny_synth_config(networks=["DRT"])
    regions = network_regions("DRT", synth["region_cell_m"], tuple(synth["split_fractions"]))
    lights = np.zeros(len(SPLITS))
    for links in network_index("DRT").tl_links.values():
        for split in {regions.lanes[c] for link in links for c in link if c in regions.lanes}:
            lights[SPLITS.index(split)] += 1
    assert np.all(lights > 0), lights
    np.testing.assert_allclose(lights / lights.sum(), [0.7, 0.1, 0.2], atol=0.05)


def test_cell_deal_gives_every_split_road_when_three_cells_allow() -> None:
    # fkk_in's shape at 400 m: one cell with 71 % of the road, three small ones (m)
    km = {(0, 0): 1050.0, (0, 1): 210.0, (1, 0): 140.0, (1, 1): 70.0, (2, 2): 0.0}
    split_of = deal_cells("toy", km, (0.7, 0.1, 0.2))
    assert split_of[(0, 0)] == "train" and set(split_of.values()) == set(SPLITS)
    assert split_of == deal_cells("toy", dict(reversed(km.items())), (0.7, 0.1, 0.2))
    two = deal_cells("toy", {(0, 0): 500.0, (5, 5): 100.0}, (0.7, 0.1, 0.2))
    assert sorted(two.values()) == ["test", "train"]  # two cells: val, the smallest share, goes


def test_scene_ego_lanes_lie_in_the_split_region(tiny_cache: SceneCache) -> None:
    synth = tiny_synth_config()
    regions = network_regions("bs3d", synth["region_cell_m"], tuple(synth["split_fractions"])).lanes
    layers = network_index("bs3d").layers
    polygons = {
        lid: Polygon(lane.polygon) for lid, lane in layers.lanes.items() if regions[lid] != "test"
    }
    tree = shapely.STRtree(list(polygons.values()))
    for scene in tiny_cache:
        assert regions[scene.route_lane_ids[0]] in SPLITS
        # no ego position inside a lane that belongs only to another split's region
        for point in scene.ego_states[::10, :2]:
            hits = tree.query(Point(point), predicate="within")
            if len(hits):
                owner = [
                    lid
                    for lid, lane in layers.lanes.items()
                    if Polygon(lane.polygon).contains(Point(point))
                ]
                assert any(regions[lid] == "test" for lid in owner), scene.token


def _toy_map(turn: float) -> MapLayers:
    """A straight 50 m lane into a connector that turns by ``turn`` rad, then a 50 m lane."""

    def lane(lane_id: str, layer: str, centerline: np.ndarray, block: str) -> Lane:
        poly = LineString(centerline).buffer(1.75, cap_style="flat")
        return Lane(
            lane_id,
            lane_id,
            layer,
            block,
            np.asarray(poly.exterior.coords)[:-1],
            centerline,
            10.0,
            3.5,
        )

    arc = np.array(
        [
            [50 + 10 * np.sin(a), 10 * np.sign(turn) * (1 - np.cos(a))]
            for a in np.linspace(0, abs(turn), 8)
        ]
    )
    end = arc[-1]
    direction = np.array([np.cos(turn), np.sin(turn)])
    lanes = {
        "1": lane("1", LANE, np.array([[0.0, 0.0], [50.0, 0.0]]), "10"),
        "2": lane("2", LANE_CONNECTOR, arc, "20"),
        "3": lane("3", LANE, np.array([end, end + 50 * direction]), "30"),
    }
    lanes["1"].outgoing, lanes["2"].incoming, lanes["2"].outgoing, lanes["3"].incoming = (
        ["2"],
        ["1"],
        ["3"],
        ["2"],
    )
    blocks = {
        b: Roadblock(
            b, b, ROADBLOCK if b != "20" else ROADBLOCK_CONNECTOR, lanes[lid].polygon, [lid]
        )
        for b, lid in (("10", "1"), ("20", "2"), ("30", "3"))
    }
    return MapLayers("toy", lanes, blocks, {})


@pytest.mark.parametrize(("turn", "expected"), [(np.pi / 2, 0), (0.0, 1), (-np.pi / 2, 2)])
def test_driving_command_follows_navsim_definition(turn: float, expected: int) -> None:
    layers = _toy_map(turn)
    line = route_centerline(layers, "1", ["10", "20", "30"], ["1", "2", "3"])
    assert line.shape[1] == 3 and np.allclose(line[0, :2], [0, 0])
    assert driving_command(line, np.array([45.0, 0.0, 0.0])) == expected  # the turn is within 20 m
    assert driving_command(line, np.array([5.0, 0.0, 0.0])) == 1  # 20 m ahead is still straight


def test_unknown_network_is_a_config_error() -> None:
    from drift.data.synth.networks import network_path

    with pytest.raises(
        ConfigError, match="unknown network 'Atlantis'; valid networks: A10KW, DRT, bs3d, fkk_in"
    ):
        network_path("Atlantis")
