"""The closed loop's live observation (drift/closed_loop/observe.py) against the cache.

At a cached scene's own step, fed with the scene's logged ego states and the re-simulated
log's frames, the live scene must be the cached scene's history and its images bit for bit:
the observer and the builder share their arithmetic, so any drift between them shows here.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from drift.closed_loop.frames import recorded_frame
from drift.closed_loop.observe import LiveObserver, frame_box_dicts
from drift.closed_loop.provenance import resolve
from drift.data.cache import SceneCache
from drift.data.scene import CURRENT_FRAME, CURRENT_STATE, NUM_HISTORY_FRAMES, NUM_STATES
from drift.data.synth.camera import CameraModel
from drift.data.synth.scenes import route_from_edges, stable_hex
from drift.data.synth.simulate import FRAME_STEPS
from drift.errors import DriftError
from drift.scoring.constants import STATE_SIZE
from drift.scoring.metric_cache import frame_boxes

HISTORY_OFFSETS = [(f - NUM_HISTORY_FRAMES + 1) * FRAME_STEPS for f in range(NUM_HISTORY_FRAMES)]
AGENT_FIELDS = ("agent_frame", "agent_track", "agent_type", "agent_box", "agent_velocity")


def logged_inputs(log, scene, step: int):  # noqa: ANN001
    """(driven, frames, lights) of the unperturbed replay at ``step``: the scene's logged ego
    states, the log's frames at the 4 history frame steps and its light states of 1.5 s."""
    driven = np.zeros((CURRENT_STATE + 1, STATE_SIZE))  # steering etc. 0: observe reads X … AY
    driven[:, :7] = scene.ego_states[: CURRENT_STATE + 1]
    frames = [recorded_frame(log, step + offset) for offset in HISTORY_OFFSETS]
    lights = [log.tl_states[step + offset] for offset in range(-CURRENT_STATE, 1)]
    return driven, frames, lights


def observer(cache: SceneCache, scene, cutter, ghost: bool = False) -> LiveObserver:  # noqa: ANN001
    request = cache.manifest
    camera = CameraModel.cam_f0(int(request["image_width"]))
    return LiveObserver(
        scene,
        cutter,
        cache.map(scene.map_name),
        camera,
        ghost=ghost,
        agent_radius=request["source_config"]["agent_radius_m"],
    )


def knowable_edge(cutter, log, ego_id: str, step: int) -> tuple[str, str | None]:  # noqa: ANN001
    """(the edge the route counts from as a live observer sees it, the cutter's). The cutter
    takes the first non-internal lane of the window from now on (5 s of future; None, the
    route's start, when the ego stays inside a junction that long); live, inside a junction,
    it is the edge the junction lane leads to. They differ when the ego is in a junction now and
    stays there 5 s, or the edge behind it is so short that the log's next lane is past it."""
    agent = log.agent_names.index(ego_id)
    rows = cutter.agent_rows[agent]
    k = int(np.flatnonzero(log.row_step[rows] == step)[0])
    names = [log.lane_names[log.row_lane[r]] for r in rows[k : k + NUM_STATES - CURRENT_STATE]]
    cut = next((n.rsplit("_", 1)[0] for n in names if not n.startswith(":")), None)
    if not names[0].startswith(":"):
        return cut, cut
    lane = cutter.layers.lanes[cutter.index.lane_of_sumo[names[0]]]
    edge_of = {rb: e for e, rb in cutter.index.roadblock_of_edge.items()}
    return edge_of[cutter.layers.lanes[lane.outgoing[0]].roadblock_id], cut


def assert_history_equal(live, scene) -> None:  # noqa: ANN001
    history = scene.agent_frame < NUM_HISTORY_FRAMES  # the cut's rows are in frame order
    assert np.array_equal(live.ego_poses[:NUM_HISTORY_FRAMES], scene.ego_poses[:NUM_HISTORY_FRAMES])
    assert np.array_equal(live.ego_velocity[:4], scene.ego_velocity[:4])
    assert np.array_equal(live.ego_acceleration[:4], scene.ego_acceleration[:4])
    assert np.array_equal(
        live.ego_states[: CURRENT_STATE + 1], scene.ego_states[: CURRENT_STATE + 1]
    )
    for name in AGENT_FIELDS:
        assert np.array_equal(getattr(live, name), getattr(scene, name)[history]), name
    # tracks are numbered by first appearance: the history's tracks come first in the cache
    assert live.agent_tokens == scene.agent_tokens[: len(live.agent_tokens)]
    assert live.tl_connector_ids == scene.tl_connector_ids
    assert np.array_equal(live.tl_state[: CURRENT_STATE + 1], scene.tl_state[: CURRENT_STATE + 1])
    assert np.array_equal(live.driving_command, scene.driving_command)
    assert (live.source, live.split, live.log_name, live.map_name, live.timestamp_us) == (
        scene.source,
        scene.split,
        scene.log_name,
        scene.map_name,
        scene.timestamp_us,
    )


def assert_route_equal(live, scene) -> None:  # noqa: ANN001
    assert live.route_roadblock_ids == scene.route_roadblock_ids
    assert live.route_lane_ids == scene.route_lane_ids
    assert np.array_equal(live.route_centerline, scene.route_centerline)


@pytest.mark.parametrize("ghost", [False, True], ids=["reactive", "log_replay"])
def test_live_scene_at_the_scene_step_is_the_cached_scene(drt_cache: SceneCache, ghost: bool):
    """Every scene of the DRT cache (traffic lights, multi-lane roads): history fields, light
    states, route, commands and the 4 camera frames bit for bit, the planner's ego seen through
    SUMO (reactive) or through the map (log-replay's ghost)."""
    exact_routes = 0
    for scene in drt_cache:
        ref, log, cutter = resolve(drt_cache, scene.token)
        driven, frames, lights = logged_inputs(log, scene, ref.step)
        live, images = observer(drt_cache, scene, cutter, ghost).observe(
            driven, frames, ref.ego_id, lights
        )
        assert_history_equal(live, scene)
        assert np.array_equal(images, drt_cache.images(scene.token))
        seen, cut = knowable_edge(cutter, log, ref.ego_id, ref.step)
        if seen == cut:
            assert_route_equal(live, scene)
            exact_routes += 1
        else:  # the one difference: the edge counted from (observe.py _current_edge)
            edges = log.agent_route[log.agent_names.index(ref.ego_id)]
            cached = (scene.route_roadblock_ids, scene.route_lane_ids)
            assert cached == route_from_edges(cutter.index, edges, cut)
            live_route = (live.route_roadblock_ids, live.route_lane_ids)
            assert live_route == route_from_edges(cutter.index, edges, seen)
        # a live scene has no future: every later state is the present held
        assert (live.ego_states[CURRENT_STATE + 1 :] == live.ego_states[CURRENT_STATE]).all()
        assert (live.ego_poses[NUM_HISTORY_FRAMES:] == live.ego_pose).all()
        assert (live.tl_state[CURRENT_STATE + 1 :] == live.tl_state[CURRENT_STATE]).all()
        assert live.extras == {} and len(live.tl_state) == NUM_STATES
    assert exact_routes >= len(drt_cache) * 2 // 3  # 24 of 30 measured


def test_the_next_decision_reuses_frames_and_is_the_successor(drt_cache: SceneCache):
    """One observer over two decisions 0.5 s apart (a scene and its successor in the cache):
    the second reuses 3 frames rendered by the first and still gives the successor's images."""
    pairs = [(drt_cache.scene(s.predecessor_token), s) for s in drt_cache if s.predecessor_token]
    assert pairs
    first, second = pairs[0]
    ref, log, cutter = resolve(drt_cache, first.token)
    watch = observer(drt_cache, first, cutter)
    watch.observe(*logged_inputs(log, first, ref.step)[:2], ref.ego_id)
    rendered = dict(watch._rendered)
    step = ref.step + FRAME_STEPS
    driven, frames, lights = logged_inputs(log, second, step)
    live, images = watch.observe(driven, frames, ref.ego_id, lights)
    assert_history_equal(live, second)
    assert np.array_equal(images, drt_cache.images(second.token))
    reused = [k for k in rendered if watch._rendered.get(k) is rendered[k]]
    assert len(reused) == 3  # the 3 shared instants, same patch (held in the successor too)


def test_without_per_step_lights_a_step_holds_the_last_frame(drt_cache: SceneCache):
    scene = next(s for s in drt_cache if s.tl_connector_ids)
    ref, log, cutter = resolve(drt_cache, scene.token)
    live, _ = observer(drt_cache, scene, cutter).observe(
        *logged_inputs(log, scene, ref.step)[:2], ref.ego_id
    )
    frame_rows = np.arange(0, CURRENT_STATE + 1, FRAME_STEPS)
    assert np.array_equal(live.tl_state[frame_rows], scene.tl_state[frame_rows])
    held = np.repeat(scene.tl_state[frame_rows], FRAME_STEPS, axis=0)[: CURRENT_STATE + 1]
    assert np.array_equal(live.tl_state[: CURRENT_STATE + 1], held)


def test_frame_box_dicts_are_the_scorer_boxes_of_the_scene(drt_cache: SceneCache):
    """The per-step boxes the episode metrics read: at the scene's step, the agents of its
    current frame as metric_cache.frame_boxes gives them (plus the agents beyond the radius)."""
    scene = next(iter(drt_cache))
    ref, log, _ = resolve(drt_cache, scene.token)
    boxes = frame_box_dicts(recorded_frame(log, ref.step), scene.log_name, ref.ego_id)
    expected = frame_boxes(scene, CURRENT_FRAME)
    by_token = {box["token"]: box for box in boxes}
    assert expected and [by_token[box["token"]] for box in expected] == expected
    assert stable_hex("track", scene.log_name, ref.ego_id) not in by_token


def test_bad_inputs_are_one_line_errors(drt_cache: SceneCache):
    scene = next(iter(drt_cache))
    ref, log, cutter = resolve(drt_cache, scene.token)
    watch = observer(drt_cache, scene, cutter)
    driven, frames, _ = logged_inputs(log, scene, ref.step)
    with pytest.raises(DriftError, match="need \\(16, 11\\)"):
        watch.observe(driven[:, :7], frames, ref.ego_id)
    with pytest.raises(DriftError, match="0.5 s apart"):
        watch.observe(driven, [frames[0], *frames[:3]], ref.ego_id)
    with pytest.raises(DriftError, match="need 4"):
        watch.observe(driven, frames[1:], ref.ego_id)
    with pytest.raises(DriftError, match="not a vehicle"):
        watch.observe(driven, frames, "no-such-vehicle")
    with pytest.raises(DriftError, match="needs the ego's SUMO id"):
        observer(drt_cache, scene, cutter).observe(driven, frames, None)
    with pytest.raises(DriftError, match="only synth scenes"):
        observer(drt_cache, replace(scene, source="navsim"), cutter)
