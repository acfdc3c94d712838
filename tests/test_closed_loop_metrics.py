"""Closed-loop episode metrics (drift/closed_loop/metrics.py) against the scorer's own metrics."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon

from drift.closed_loop.frames import AgentFrame
from drift.closed_loop.metrics import (
    CLS_MULTIPLIERS,
    CLS_WEIGHTS,
    EpisodeRecord,
    closed_loop_score,
    episode_metrics,
    red_connectors,
)
from drift.closed_loop.track import initial_state, state_vectors
from drift.data.cache import SceneCache
from drift.data.map import LANE_CONNECTOR
from drift.data.scene import CURRENT_FRAME, CURRENT_STATE, TL_GREEN, TL_RED
from drift.errors import DriftError
from drift.scoring.baselines import constant_velocity_poses
from drift.scoring.constants import HEADING, VX, X, Y
from drift.scoring.ego import ego_corners
from drift.scoring.metric_cache import frame_boxes, from_scene, interpolate_tracks, red_light_steps
from drift.scoring.reference import metrics as M
from drift.scoring.reference.pdm_score import _v2_metrics, score_proposals_v1, score_v1

V1_KEYS = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance")
STEPS = 41  # navsim.md §3.1: the scorer's 4 s at 10 Hz
V2_FRAMES = 9  # navsim.md §3.5: 2 Hz frames 0 … 4.0 s
NAVSIM_RULES = {"dac_tolerance_m": 0.0, "red_light_entry": False}  # the scorer's DAC and TLC


def _scene_boxes(scene) -> list[list[dict]]:  # noqa: ANN001
    """The scene's own agents at the 41 steps, interpolated as the metric cache does."""
    frames = [frame_boxes(scene, CURRENT_FRAME + k) for k in range(V2_FRAMES)]
    return interpolate_tracks(frames, STEPS)


def _scene_reds(scene) -> list[set[str]]:  # noqa: ANN001
    """The scene's red connectors per step, each 2 Hz frame held for 5 steps (navsim.md §4.1)."""
    return [set(scene.red_connectors(CURRENT_STATE + 5 * (t // 5))) for t in range(STEPS)]


def _episode(scene, states: np.ndarray, **changes) -> EpisodeRecord:  # noqa: ANN001
    record = EpisodeRecord(
        token=scene.token, planner="test", mode="log-replay", seed=0, states=states,
        boxes=_scene_boxes(scene), red_connectors=_scene_reds(scene),
        route_lane_ids=list(scene.route_lane_ids), human_states=states,
    )  # fmt: skip
    return dataclasses.replace(record, **changes)


def _plans(scene) -> dict[str, np.ndarray]:  # noqa: ANN001
    """The human plan and plans that break it (swerves into other lanes and off the road,
    twice the speed, backwards): each metric meets both values on the scenes tested."""
    human = scene.human_trajectory().astype(np.float64)
    ramp = np.linspace(0.125, 1.0, 8)
    plans = {"human": human}
    for offset in (3.5, -3.5, 8.0, -8.0):
        plans[f"swerve {offset}"] = human + np.outer(ramp, [0.0, offset, 0.0])
    speed = float(np.hypot(*scene.ego_velocity[CURRENT_FRAME]))
    plans["fast"] = constant_velocity_poses(2 * speed + 3)
    plans["backwards"] = human * np.array([-0.3, 1.0, 1.0])
    return plans


def test_a_four_second_episode_scores_as_the_scorer_does(scored_cache: Path) -> None:
    """The human's 4 s, simulated as the scorer does, and six plans that break it, as episodes
    with the scene's own boxes: NC, DAC, DDC, comfort (v1 windows) and raw progress equal PDMS's
    sub-metrics, TTC and TLC EPDMS's; the logged human states equal the scorer's metrics of them.
    Every metric takes both values somewhere, so the equality is not one of 1s. (With NAVSIM's
    DAC and TLC rules; closed loop's own tolerance and red-light entry are tested below.)"""
    cache = SceneCache(scored_cache)
    below_one = dict.fromkeys((*V1_KEYS, "comfort", "time_to_collision"), 0)
    for token in cache.tokens[::2]:  # 6 of the 12 scenes: each metric still meets both values
        scene = cache.scene(token)
        layers = cache.map(scene.map_name)
        v1_cache, v2_cache = from_scene(scene, layers), from_scene(scene, layers, "v2")
        for name, plan in _plans(scene).items():
            result = score_v1(v1_cache, plan)
            metrics = episode_metrics(_episode(scene, result.simulated), layers, "v1",
                                      **NAVSIM_RULES)  # fmt: skip
            v2 = _v2_metrics(v2_cache, result.simulated[None], v2_cache.observation, False)
            case = f"{token} {name}"
            for key in (*V1_KEYS, "comfort"):
                assert metrics[key] == result.metrics[key], (case, key)
                below_one[key] += metrics[key] < 1
            assert metrics["time_to_collision"] == v2["time_to_collision_within_bound"][0], case
            below_one["time_to_collision"] += metrics["time_to_collision"] < 1
            assert metrics["traffic_light_compliance"] == v2["traffic_light_compliance"][0], case
            assert metrics["ego_progress_m"] == result.raw_progress_m, case
            assert 0.0 <= closed_loop_score(metrics) <= 1.0
            for key, kind in (("no_at_fault_collisions", "collision"),
                              ("drivable_area_compliance", "drivable_area"),
                              ("driving_direction_compliance", "driving_direction")):  # fmt: skip
                assert (metrics[f"first_{kind}_s"] is None) == (metrics[key] == 1.0), case
        logged = state_vectors(scene.ego_states[CURRENT_STATE : CURRENT_STATE + STEPS])
        metrics = episode_metrics(_episode(scene, logged), layers, "v1", **NAVSIM_RULES)
        scorer = score_proposals_v1(v1_cache, logged[None])
        for key in (*V1_KEYS, "comfort"):
            assert metrics[key] == scorer[key][0], (token, "logged", key)
        assert metrics["progress_ratio"] == 1.0 and metrics["ego_makes_progress"] == 1.0
    assert all(below_one.values()), below_one


def test_red_light_on_the_route_met_by_the_ego_is_an_infraction(scored_cache: Path) -> None:
    """A route connector the human drives onto, red from 1.0 s on: TLC 0 from the first step
    its box meets it, as the scorer's red lights of the same scene give; red off the route or
    before the ego arrives is no infraction."""
    cache = SceneCache(scored_cache)
    checked = 0
    for token in cache.tokens:
        scene = cache.scene(token)
        layers = cache.map(scene.map_name)
        states = score_v1(from_scene(scene, layers), scene.human_trajectory()).simulated
        corners = [Polygon(c) for c in ego_corners(states)]
        for cid in scene.route_lane_ids:
            lane = layers.lanes[cid]
            touch = [p.intersects(Polygon(lane.polygon)) for p in corners]
            if lane.layer != LANE_CONNECTOR or not any(touch[10:]) or any(touch[:10]):
                continue
            tl_state = np.full((len(scene.tl_state), 1), TL_GREEN, dtype=np.uint8)
            tl_state[CURRENT_STATE + 10 :] = TL_RED  # the 2 Hz frame at 1.0 s on
            red_scene = dataclasses.replace(scene, tl_connector_ids=[cid], tl_state=tl_state)
            reds = [set(ids) for ids in ([c[len("red_light_") :] for c in step[0]]
                    for step in red_light_steps(red_scene, layers, STEPS))]  # fmt: skip
            observation = SimpleNamespace(red_lights=red_light_steps(red_scene, layers, STEPS))
            metrics = episode_metrics(_episode(scene, states, red_connectors=reds), layers)
            expected = M.traffic_light_compliance(observation, states[None])[0]
            assert metrics["traffic_light_compliance"] == expected == 0.0
            assert metrics["first_red_light_s"] == pytest.approx(0.1 * touch.index(True))
            assert metrics["first_infraction_s"] <= metrics["first_red_light_s"]
            assert closed_loop_score(metrics) == 0.0
            off_route = dataclasses.replace(_episode(scene, states, red_connectors=reds),
                                            route_lane_ids=[c for c in scene.route_lane_ids
                                                            if c != cid])  # fmt: skip
            # off the (uncorrected) route the light is not the ego's (navsim.md §4.1)
            assert episode_metrics(off_route, layers)["traffic_light_compliance"] == 1.0
            early = [{cid} if t < 10 else set() for t in range(STEPS)]  # red before it arrives
            metrics = episode_metrics(_episode(scene, states, red_connectors=early), layers)
            assert metrics["traffic_light_compliance"] == 1.0
            assert metrics["first_red_light_s"] is None
            # red from the step after the ego entered on green: no violation in closed loop
            # (the light changed while it crossed), one under NAVSIM's any-step rule
            entered = touch.index(True)
            late = [{cid} if t > entered else set() for t in range(STEPS)]
            record = _episode(scene, states, red_connectors=late)
            assert episode_metrics(record, layers)["traffic_light_compliance"] == 1.0
            assert (
                episode_metrics(record, layers, **NAVSIM_RULES)["traffic_light_compliance"] == 0.0
            )
            checked += 1
            break
    assert checked >= 1


def test_drivable_area_tolerates_nuplans_threshold(scored_cache: Path) -> None:
    """The human's 4 s pushed sideways step by step: NAVSIM's DAC fails as soon as a corner is
    off the drivable area, closed loop's only once one is more than 0.3 m off (nuPlan's
    max_violation_threshold), and some offsets lie in between."""
    from drift.closed_loop.metrics import DAC_TOLERANCE_M

    cache = SceneCache(scored_cache)
    scene = cache.scene(cache.tokens[0])
    layers = cache.map(scene.map_name)
    human = score_v1(from_scene(scene, layers), scene.human_trajectory()).simulated
    left = np.array([-np.sin(human[0, HEADING]), np.cos(human[0, HEADING])])
    drivable = shapely.union_all([Polygon(p) for p in _drivable(layers, human)])
    between = 0
    for offset in np.linspace(0.0, 6.0, 61):
        states = human.copy()
        states[:, [X, Y]] += offset * left
        worst = max(float(max(shapely.distance(drivable, shapely.points(c))))
                    for c in ego_corners(states))  # fmt: skip
        record = _episode(scene, states)
        tolerant = episode_metrics(record, layers)["drivable_area_compliance"]
        strict = episode_metrics(record, layers, **NAVSIM_RULES)["drivable_area_compliance"]
        assert tolerant == float(worst <= DAC_TOLERANCE_M), offset
        assert strict <= tolerant
        between += strict == 0.0 and tolerant == 1.0
    assert between >= 1


def _drivable(layers, states):  # noqa: ANN001, ANN202
    """The episode map's drivable polygons (ROADBLOCK, INTERSECTION, CARPARK)."""
    from drift.closed_loop.metrics import episode_map
    from drift.data.map import DRIVABLE_LAYERS

    episode = episode_map(layers, states, [])
    return [p for p, t in zip(episode.map_polygons, episode.map_types, strict=True)
            if t in DRIVABLE_LAYERS]  # fmt: skip


def _straight(state: np.ndarray, steps: int, speed: float) -> np.ndarray:
    """(steps, 11) constant velocity along the initial heading, 0.1 s apart."""
    t = np.arange(steps) * 0.1
    states = np.zeros((steps, 11))
    states[:, X] = state[X] + speed * t * np.cos(state[HEADING])
    states[:, Y] = state[Y] + speed * t * np.sin(state[HEADING])
    states[:, HEADING], states[:, VX] = state[HEADING], speed
    return states


def test_constant_velocity_leaving_the_road_and_a_stopped_ego(scored_cache: Path) -> None:
    """15 s straight on at the takeover speed, no other agents: where a corner leaves the
    map's drivable area by more than nuPlan's 0.3 m (checked here on its union), DAC is 0 from
    that step and the score 0; an ego that never moves makes no progress against the human's
    and scores 0."""
    from drift.closed_loop.metrics import DAC_TOLERANCE_M

    cache = SceneCache(scored_cache)
    steps, off_road = 151, 0
    for token in cache.tokens[:6]:
        scene = cache.scene(token)
        layers = cache.map(scene.map_name)
        state = initial_state(scene)
        states = _straight(state, steps, float(np.hypot(*scene.ego_velocity[CURRENT_FRAME])))
        record = _episode(scene, states, boxes=[[] for _ in range(steps)],
                          red_connectors=[set() for _ in range(steps)], mode="reactive")  # fmt: skip
        metrics = episode_metrics(record, layers)
        area = layers.drivable_area()
        outside = [max(area.distance(shapely.Point(c)) for c in box) > DAC_TOLERANCE_M
                   for box in ego_corners(states)]  # fmt: skip
        if not any(outside):
            assert metrics["drivable_area_compliance"] == 1.0
            continue
        off_road += 1
        assert metrics["drivable_area_compliance"] == 0.0
        assert metrics["first_drivable_area_s"] == pytest.approx(0.1 * outside.index(True))
        assert metrics["first_infraction_s"] <= metrics["first_drivable_area_s"]
        assert metrics["duration_s"] == pytest.approx(15.0)
        assert metrics["no_at_fault_collisions"] == 1.0 and metrics["first_collision_s"] is None
        assert closed_loop_score(metrics) == 0.0
        stopped = np.tile(state, (steps, 1))
        stopped[:, VX:] = 0.0
        metrics = episode_metrics(dataclasses.replace(record, states=stopped), layers)
        assert metrics["ego_progress_m"] == 0.0 and metrics["human_progress_m"] > 10.0
        assert metrics["ego_makes_progress"] == 0.0 and closed_loop_score(metrics) == 0.0
    assert off_road >= 1


def test_closed_loop_score_is_nuplans_weighting() -> None:
    perfect = dict.fromkeys((*CLS_MULTIPLIERS, *CLS_WEIGHTS), 1.0)
    assert closed_loop_score(perfect) == 1.0
    for key in CLS_MULTIPLIERS:
        assert closed_loop_score({**perfect, key: 0.0}) == 0.0, key
    assert closed_loop_score({**perfect, "no_at_fault_collisions": 0.5}) == 0.5
    # nuPlan: progress 5, TTC 5, speed limit 4, comfort 2 (of 16)
    assert closed_loop_score({**perfect, "progress_ratio": 0.5}) == pytest.approx(13.5 / 16)
    assert closed_loop_score({**perfect, "time_to_collision": 0.0}) == pytest.approx(11 / 16)
    assert closed_loop_score({**perfect, "speed_limit_compliance": 0.0}) == pytest.approx(0.75)
    assert closed_loop_score({**perfect, "comfort": 0.0}) == pytest.approx(14 / 16)
    with pytest.raises(DriftError, match="lack comfort"):
        closed_loop_score({k: v for k, v in perfect.items() if k != "comfort"})


def test_red_connectors_follow_the_scene_cutters_signal_mapping(scored_cache: Path) -> None:
    """'r' and 'u' are red, yellow and green are not, connectors off the map are dropped."""
    cache = SceneCache(scored_cache)
    layers = cache.map(cache.scene(cache.tokens[0]).map_name)
    connectors = [i for i, lane in layers.lanes.items() if lane.layer == LANE_CONNECTOR][:5]
    links = {cid: (k // 3, k % 3) for k, cid in enumerate(connectors)}
    links["not-on-the-map"] = (1, 2)
    cutter = SimpleNamespace(tl_of_connector=links, layers=layers,
                             log=SimpleNamespace(tl_ids=["a", "b"]))  # fmt: skip
    frame = AgentFrame(0, [], np.zeros(0, np.int8), [], np.zeros((0, 3)), np.zeros((0, 6)), [],
                       ["ruy", "YGr"])  # fmt: skip
    assert red_connectors(cutter, frame) == {connectors[0], connectors[1]}
    frame.tl_states = ["GGG", "rrr"]
    assert red_connectors(cutter, frame) == {connectors[3], connectors[4]}
    frame.tl_states = ["r", "rr"]  # short state strings: the links past their end are green
    assert red_connectors(cutter, frame) == {connectors[0], connectors[3], connectors[4]}
    frame.tl_states = ["G"]
    with pytest.raises(DriftError, match="1 traffic-light states for the log's 2"):
        red_connectors(cutter, frame)


def test_malformed_episodes_refused(scored_cache: Path) -> None:
    cache = SceneCache(scored_cache)
    scene = cache.scene(cache.tokens[0])
    layers = cache.map(scene.map_name)
    states = state_vectors(scene.ego_states[CURRENT_STATE : CURRENT_STATE + STEPS])
    record = _episode(scene, states)
    with pytest.raises(DriftError, match="40 boxes steps for 41 states"):
        episode_metrics(dataclasses.replace(record, boxes=record.boxes[1:]), layers)
    with pytest.raises(DriftError, match="mode 'closed'"):
        episode_metrics(dataclasses.replace(record, mode="closed"), layers)
    bad = states.copy()
    bad[3, X] = np.nan
    with pytest.raises(DriftError, match="NaN"):
        episode_metrics(dataclasses.replace(record, states=bad), layers)
    failed = episode_metrics(dataclasses.replace(record, end_reason="planner_error"), layers)
    assert failed["no_planner_error"] == 0.0 and closed_loop_score(failed) == 0.0
