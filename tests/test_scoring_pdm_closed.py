"""PDM-Closed (navsim.md §3.14) against NAVSIM's official metric caches (golden_v1.json), plus unit
checks of the parts the golden scenes do not exercise (route correction fixes, Dijkstra fallback,
forecast)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.interpolate import interp1d
from shapely.geometry import Polygon

from drift.data.map import LANE, ROADBLOCK, ROADBLOCK_CONNECTOR, Lane, MapLayers, Roadblock
from drift.scoring.golden import golden_map_layers
from drift.scoring.metric_cache import from_golden
from drift.scoring.reference.pdm_closed import (
    golden_detections,
    golden_red_connectors,
    pdm_closed,
)
from drift.scoring.reference.pdm_forecast import (
    OBSERVATION_SAMPLES,
    build_forecast,
    scoring_observation,
)
from drift.scoring.reference.pdm_path import (
    PDMPath,
    dijkstra_lanes,
    route_centerline,
    route_lane_ids_of,
)
from drift.scoring.reference.route_correction import correct_route

GOLDEN = Path(__file__).parent / "data" / "golden" / "golden_v1.json"
TOLERANCE = 1e-6


@pytest.fixture(scope="module")
def golden() -> dict:
    if not GOLDEN.exists():
        pytest.skip("golden_v1.json is missing")
    return json.loads(GOLDEN.read_text())


def _scene_names() -> list[str]:
    if not GOLDEN.exists():
        return []
    return [s["name"] for s in json.loads(GOLDEN.read_text())["scenes"]]


def _scene(golden: dict, name: str) -> dict:
    return next(s for s in golden["scenes"] if s["name"] == name)


def _inputs(scene: dict) -> tuple:
    cache = from_golden(
        scene, "v1"
    )  # its ego_state: the official initial EgoState as an (11,) vector
    return (
        golden_map_layers(scene),
        cache.ego_state,
        cache.time_us,
        list(scene["route_roadblock_ids"]),
        golden_detections(scene),
        golden_red_connectors(scene),
    )


def _resample(path: np.ndarray, n: int) -> np.ndarray:
    """(n, 3) path states at n equal arc-length fractions (for paths with other vertex counts)."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1))])
    return interp1d(s, path, axis=0)(np.linspace(0.0, s[-1], n))


# ---- golden scenes -------------------------------------------------------------------------------
@pytest.mark.parametrize("name", _scene_names())
def test_route_lane_ids_match_official(golden: dict, name: str) -> None:
    scene = _scene(golden, name)
    layers, ego, *_ = _inputs(scene)
    route = correct_route(layers, ego, scene["route_roadblock_ids"])
    ours = route_lane_ids_of(layers, route)
    official = scene["metric_cache"]["route_lane_ids"]
    assert set(ours) == set(official)
    assert (
        ours == official
    )  # order: route roadblock order, then interior lanes (``_route_lane_dict``)


@pytest.mark.parametrize("name", _scene_names())
def test_centerline_matches_official(golden: dict, name: str) -> None:
    scene = _scene(golden, name)
    layers, ego, *_ = _inputs(scene)
    ours = route_centerline(layers, ego, correct_route(layers, ego, scene["route_roadblock_ids"]))
    official = np.asarray(scene["metric_cache"]["centerline"], dtype=float)
    if ours.shape != official.shape:  # not the case for the 6 golden scenes
        print(f"{name}: {len(ours)} vertices vs official {len(official)}; comparing resampled")
        ours, official = _resample(ours, 200), _resample(official, 200)
    err = float(np.abs(ours - official).max())
    print(f"{name}: centerline {len(ours)} vertices, max |error| {err:.3e}")
    np.testing.assert_allclose(ours, official, rtol=0, atol=TOLERANCE)


@pytest.mark.parametrize("name", _scene_names())
def test_trajectory_matches_official(golden: dict, name: str) -> None:
    scene = _scene(golden, name)
    result = pdm_closed(*_inputs(scene))
    mc = scene["metric_cache"]
    official = np.array([p["rear_axle"] for p in mc["pdm_closed_trajectory"]], dtype=float)
    times = np.array([p["time_us"] for p in mc["pdm_closed_trajectory"]], dtype=np.int64)
    xy_err = float(np.abs(result.states[:, :2] - official[:, :2]).max())
    dh = result.states[:, 2] - official[:, 2]
    h_err = float(np.abs(np.arctan2(np.sin(dh), np.cos(dh))).max())
    print(
        f"{name}: chosen proposal {result.debug['chosen']} (lateral {result.debug['chosen'] // 5}, "
        f"speed fraction {0.2 * (result.debug['chosen'] % 5 + 1):.1f}); "
        f"max |error| x, y {xy_err:.3e} m, "
        f"heading {h_err:.3e} rad"
    )
    assert result.states.shape == (51, 11)
    np.testing.assert_array_equal(result.times_us, times)
    assert xy_err <= TOLERANCE and h_err <= TOLERANCE
    assert np.all(result.states[:, 3:] == 0.0)
    assert result.route_lane_ids == mc["route_lane_ids"]
    np.testing.assert_allclose(
        result.centerline, np.asarray(mc["centerline"]), rtol=0, atol=TOLERANCE
    )


@pytest.mark.parametrize("name", _scene_names())
def test_observation_input_gives_the_same_trajectory(golden: dict, name: str) -> None:
    """The approximate Observation input (step 0 of the GT observation) on the golden scenes."""
    scene = _scene(golden, name)
    layers, ego, time_us, route, _, red = _inputs(scene)
    result = pdm_closed(layers, ego, time_us, route, from_golden(scene, "v1").observation, red)
    official = np.array([p["rear_axle"] for p in scene["metric_cache"]["pdm_closed_trajectory"]])
    assert np.abs(result.states[:, :2] - official[:, :2]).max() <= TOLERANCE


def test_first_idm_step_brakes_on_the_zero_lead_row(golden: dict) -> None:
    """quirk (pinned by every moving golden scene): step 1 reuses the zero lead row of step 0."""
    scene = _scene(golden, "straight_free")
    result = pdm_closed(*_inputs(scene))
    idm = result.debug["idm"]
    assert np.allclose(idm[:, 1, 1], 10.0 - 0.1 * 3.0)  # v₀ = 10 m/s, clipped at −b = −3 m/s²
    assert np.allclose(idm[:, 1, 0] - idm[:, 0, 0], 1.0)  # position uses the previous velocity


# ---- synthetic maps: parts the golden scenes do not exercise -------------------------------------
def _rect(x0: float, x1: float, y: float, half: float = 1.75) -> np.ndarray:
    return np.array([[x0, y - half], [x1, y - half], [x1, y + half], [x0, y + half]], dtype=float)


def _lane(
    lane_id: str, rb: str, x0: float, x1: float, y: float = 0.0, incoming=(), outgoing=()
) -> Lane:
    centerline = np.array([[x0, y], [x0 + 0.5 * (x1 - x0), y], [x1, y]], dtype=float)
    return Lane(
        lane_id,
        lane_id,
        LANE,
        rb,
        _rect(x0, x1, y),
        centerline,
        15.0,
        3.5,
        list(incoming),
        list(outgoing),
    )


def _chain_map(extra_roadblocks: dict | None = None) -> MapLayers:
    """Roadblocks A → B → C → D along +x (20 m each, one lane a, b, c, d), plus an isolated X."""
    names = ["A", "B", "C", "D"]
    lanes, blocks = {}, {}
    for i, n in enumerate(names):
        x0, x1 = 20.0 * i, 20.0 * (i + 1)
        inc = [names[i - 1].lower()] if i else []
        out = [names[i + 1].lower()] if i + 1 < len(names) else []
        lanes[n.lower()] = _lane(n.lower(), n, x0, x1, incoming=inc, outgoing=out)
        block_in = [names[i - 1]] if i else []
        block_out = [names[i + 1]] if i + 1 < len(names) else []
        blocks[n] = Roadblock(n, n, ROADBLOCK, _rect(x0, x1, 0.0), [n.lower()], block_in, block_out)
    lanes["x"] = _lane("x", "X", 0.0, 20.0, y=200.0)
    blocks["X"] = Roadblock("X", "X", ROADBLOCK, _rect(0.0, 20.0, 200.0), ["x"], [], [])
    blocks.update(extra_roadblocks or {})
    return MapLayers("chain", lanes, blocks, {})


def _ego(x: float, y: float = 0.0, heading: float = 0.0, v: float = 5.0) -> np.ndarray:
    state = np.zeros(11)
    state[:4] = x, y, heading, v
    return state


def test_route_correction_prepends_the_off_route_start() -> None:
    layers = _chain_map()
    assert correct_route(layers, _ego(10.0), ["C", "D"]) == ["A", "B", "C", "D"]  # backward BFS


def test_route_correction_forward_search_when_backward_fails() -> None:
    layers = _chain_map()
    # X has no predecessors: the backward search fails, the forward one reaches C (within route[:3])
    assert correct_route(layers, _ego(10.0), ["X", "C", "D"]) == ["A", "B", "C", "D"]


def test_route_correction_bridges_unlinked_blocks() -> None:
    layers = _chain_map()
    assert correct_route(layers, _ego(10.0), ["A", "C", "D", "C"]) == ["A", "B", "C", "D"]


def test_route_correction_cuts_loops_at_overlapping_connectors() -> None:
    k1 = Roadblock("K1", "K1", ROADBLOCK_CONNECTOR, _rect(80.0, 90.0, 0.0), [], ["D"], ["K2"])
    k2 = Roadblock("K2", "K2", ROADBLOCK_CONNECTOR, _rect(85.0, 95.0, 0.5), [], ["K1"], [])
    layers = _chain_map({"K1": k1, "K2": k2})
    layers.roadblocks["D"].outgoing = ["K1"]
    assert correct_route(layers, _ego(10.0), ["A", "B", "C", "D", "K1", "K2"]) == [
        "A",
        "B",
        "C",
        "D",
        "K1",
    ]


def test_dijkstra_falls_back_to_the_deepest_cheapest_lane() -> None:
    layers = _chain_map()
    path, found = dijkstra_lanes(layers, "a", ["a", "b", "c"], "D")
    assert (path, found) == (["a", "b", "c"], False)
    path, found = dijkstra_lanes(layers, "a", ["a", "b", "c", "d"], "C")
    assert (path, found) == (["a", "b", "c"], True)


def test_pdm_path_matches_scipy_interp1d_and_clips() -> None:
    layers = _chain_map()
    from drift.scoring.reference.pdm_path import baseline_path

    discrete = np.concatenate(
        [baseline_path(layers, k) for k in ("a", "b", "c")]
    )  # duplicated junctions
    discrete[3:, 2] = 0.3  # a heading jump at the junction: the second duplicate's heading must win
    path = PDMPath(discrete)
    d = np.concatenate([np.linspace(-5.0, 70.0, 301), [20.0, 20.0 + 1e-9]])
    ours = path.interpolate(d)
    ref = interp1d(path.progress, path.states, axis=0)(np.clip(d, 1e-5, path.length))
    ref[:, 2] = np.arctan2(np.sin(ref[:, 2]), np.cos(ref[:, 2]))
    np.testing.assert_array_equal(ours, ref)
    assert ours[-1, 2] == pytest.approx(0.3)
    np.testing.assert_allclose(path.interpolate(np.array([-1.0]))[0], [1e-5, 0.0, 0.0], atol=1e-12)


def _box(token: str, kind: str, x: float, y: float, heading: float, vx: float, vy: float) -> dict:
    return dict(
        token=token, type=kind, x=x, y=y, heading=heading, length=4.0, width=2.0, vx=vx, vy=vy
    )


def test_forecast_constant_velocity_flip_caps_and_red_lights() -> None:
    layers = _chain_map()
    ego = _ego(10.0)
    route_lanes = ["a", "b", "c"]
    detections = [
        _box("fwd", "vehicle", 40.0, 0.0, 0.0, 4.0, 0.0),
        _box("back", "vehicle", 50.0, 3.0, 0.0, -2.0, 0.0),  # velocity opposite to its heading
        _box("cone", "traffic_cone", 30.0, 0.0, 0.5, 0.0, 0.0),
        _box("far", "vehicle", 200.0, 0.0, 0.0, 0.0, 0.0),  # > 100 m from the ego centre
    ] + [_box(f"p{i}", "pedestrian", 12.0 + i, 5.0, 0.0, 1.0, 0.0) for i in range(30)]
    forecast = build_forecast(layers, ego, detections, ["b", "d"], route_lanes)
    assert forecast.tokens[:3] == ["cone", "fwd", "back"]
    assert "far" not in forecast.tokens
    assert [t for t in forecast.tokens if t.startswith("p")] == [
        f"p{i}" for i in range(25)
    ]  # nearest 25
    assert forecast.tokens[-1] == "red_light_b"  # d is red but not on the route
    assert len(forecast.maps) == OBSERVATION_SAMPLES // 2 + 1 == 26
    k = forecast.tokens.index
    for m in (0, 5, 25):
        t = 0.2 * m
        assert forecast.maps[m][k("fwd")].centroid.x == pytest.approx(40.0 + 4.0 * t)
        assert forecast.maps[m][k("back")].centroid.x == pytest.approx(
            50.0 - 2.0 * t
        )  # flipped heading
        assert forecast.maps[m][k("cone")].centroid.x == pytest.approx(30.0)
    assert forecast[7] is forecast.maps[3]
    assert forecast.maps[0][-1].equals(Polygon(layers.lanes["b"].polygon))
    obs = scoring_observation(forecast)
    assert obs.num_steps == 52 and "red_light_b" not in obs.tokens
    assert obs.first_speed[obs.tokens.index("back")] == pytest.approx(2.0)


def test_tracks_overlapping_the_ego_are_ignored() -> None:
    layers = _chain_map()
    detections = [_box("on_ego", "traffic_cone", 11.5, 0.0, 0.0, 0.0, 0.0)]
    forecast = build_forecast(layers, _ego(10.0), detections, [], ["a", "b"])
    assert forecast.collided.tolist() == [True]
    assert scoring_observation(forecast).tokens == []


def test_pdm_closed_on_a_synthetic_chain_follows_the_centerline() -> None:
    layers = _chain_map()
    result = pdm_closed(layers, _ego(10.0, v=8.0), 0, ["A", "B", "C", "D"], [], [])
    assert result.route_roadblock_ids == ["A", "B", "C", "D"]
    assert result.debug["centerline_lanes"] == ["a", "b", "c", "d"]
    assert np.allclose(result.states[:, 1], 0.0) and np.all(np.diff(result.states[:, 0]) > 0)
    assert result.times_us[-1] == 5_000_000


# ---- the v2-ranked reference (navsim.md §3.14 step 7, §4.1) ---------------------------------------
GOLDEN_V2 = GOLDEN.with_name("golden_v2.json")


@pytest.fixture(scope="module")
def golden_v2() -> dict:
    if not GOLDEN_V2.exists():
        pytest.skip("golden_v2.json is missing")
    return json.loads(GOLDEN_V2.read_text())


def _built(golden_v2: dict, name: str, prev: bool) -> tuple[dict, np.ndarray, object]:
    """A golden v2 frame through the build path (golden_scene → add_pdm_closed): its official
    (HEAD, v2-ranked) reference and the scene with both of ours."""
    from drift.scoring.golden import golden_scene

    scene = _scene(golden_v2, name)
    block = scene["metric_cache_prev" if prev else "metric_cache"]
    official = np.array([p["rear_axle"] for p in block["pdm_closed_trajectory"]])
    return scene, official, golden_scene(scene, "v2", prev=prev, pdm_from="ours")


@pytest.mark.parametrize("prev", [False, True], ids=["now", "prev"])
@pytest.mark.parametrize("name", ["straight_free", "static_obstacle", "intersection_straight",
                                  "intersection_red", "curve", "initial_overlap"])  # fmt: skip
def test_v2_reference_matches_heads_metric_cache(golden_v2: dict, name: str, prev: bool) -> None:
    """Every golden v2 frame (12): our v2-ranked reference is HEAD's cached PDM-Closed trajectory;
    the v1-ranked one is v1.1's (checked on golden_v1 above)."""
    _, official, built = _built(golden_v2, name, prev)
    np.testing.assert_allclose(built.extras["pdm_states_v2"][:, :3], official, atol=TOLERANCE)


@pytest.mark.parametrize("name", ["static_obstacle", "curve"])
def test_v1_ranking_picks_another_proposal_on_two_official_frames(
    golden_v2: dict, name: str
) -> None:
    """On these prev frames HEAD's v2 ranking picks another proposal than v1's: the v1-ranked
    reference is 10 m / 30 m away from HEAD's, and the prev-frame EP it gives is off by up to
    0.24 / 0.39; the v2-ranked one gives the official prev-frame EP and pdm_score."""
    from drift.scoring.golden import golden_map_layers
    from drift.scoring.metric_cache import from_scene
    from drift.scoring.reference.pdm_score import score_v2

    scene, official, built = _built(golden_v2, name, prev=True)
    assert np.abs(built.extras["pdm_states"][:, :3] - official).max() > 5.0
    layers = golden_map_layers(scene)
    v2 = from_scene(built, layers, "v2")
    with_v1_reference = replace(v2, pdm_states=np.asarray(built.extras["pdm_states"]))
    wrong = 0
    for case in scene["cases"]:
        expected = case["official_prev_frame"]
        ours = score_v2(v2, case["trajectory_local_prev"])
        assert ours.metrics["ego_progress"] == pytest.approx(expected["ego_progress"], abs=1e-6)
        other = score_v2(with_v1_reference, case["trajectory_local_prev"])
        wrong += abs(other.metrics["ego_progress"] - expected["ego_progress"]) > 1e-3
    assert wrong >= 3


def test_v2_ranking_reusing_v1_equals_the_v2_scorer_alone(golden: dict) -> None:
    """The second ranking reuses v1's ego areas, NC, raw progress and TTC (cut at step 31): every
    v2 metric and score equal to a v2 scoring from scratch, on every golden scene and on a red
    light under the ego."""
    from drift.scoring.reference.pdm_score import score_proposals_v2

    results = [pdm_closed(*_inputs(s)) for s in golden["scenes"]]
    results.append(pdm_closed(_chain_map(), _ego(10.0, v=8.0), 0, ["A", "B", "C", "D"], [], ["a"]))
    for result in results:
        debug = result.debug
        alone = score_proposals_v2(debug["scoring_cache"], debug["simulated"])
        assert alone.keys() == debug["metrics_v2"].keys()
        for key, value in alone.items():
            np.testing.assert_array_equal(debug["metrics_v2"][key], value, err_msg=key)


def test_red_light_under_the_ego_gives_the_v2_tie_to_proposal_0() -> None:
    """The ego stands in a red lane connector at t = 0: the red light is ignored as a lead (the
    ego is within it) but TLC is 0 for every proposal, so every v2 score is 0 and np.argmax's first
    maximum, proposal 0 (centerline, 0.2 × the speed limit), is the v2 reference; v1 has no TLC and
    picks a faster one. Scored against each, the same agent trajectory gets another EP."""
    from drift.scoring.reference.pdm_score import score_v2
    from tests.scoring_scenes import build_cache, straight_trajectory

    result = pdm_closed(_chain_map(), _ego(10.0, v=8.0), 0, ["A", "B", "C", "D"], [], ["a"])
    assert result.debug["collided"] == ["red_light_a"]
    assert np.all(result.debug["metrics_v2"]["traffic_light_compliance"] == 0.0)
    assert np.all(result.debug["scores_v2"] == 0.0) and result.debug["chosen_v2"] == 0
    assert result.debug["chosen"] != 0
    assert result.states_v2[-1, 0] < result.states[-1, 0] - 5.0  # the slow proposal stops short
    cache = build_cache(8.0, ego_x=10.0, version="v2")
    agent = straight_trajectory(6.0)  # ahead of the v2 reference, behind the v1 one
    ep = {
        key: score_v2(replace(cache, pdm_states=states), agent).metrics["ego_progress"]
        for key, states in (("v1", result.states), ("v2", result.states_v2))
    }
    assert ep["v2"] == 1.0 and ep["v1"] < 0.75, ep
