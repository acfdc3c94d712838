"""Closed loop, part A: a cached scene's simulation found again and run live (issue 18).

On tiny_cache (20 bs3d test scenes): every scene re-simulates and re-cuts bit for bit; a live
re-run equals the recorded log; the ego moved along its own logged track leaves every other
vehicle on its log; an ego held still makes its follower stop behind it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import fields

import numpy as np
import pytest

from drift.closed_loop.frames import recorded_frame, remove_from_frame
from drift.closed_loop.provenance import (
    match_ego,
    parse_log_name,
    resolve,
    scene_step,
    source_config,
)
from drift.closed_loop.sumo_run import LiveSim
from drift.data.cache import SceneCache
from drift.data.scene import Scene
from drift.data.synth.camera import CameraModel
from drift.data.synth.scene_frames import render_frames
from drift.data.synth.scenes import Candidate
from drift.errors import DriftError

FOLLOWED = "345db0e339dd593d"  # tiny_cache's scene whose ego (v5) has a follower (v8) 19 m behind
REPLAY_STEPS = 50  # 5 s of the ego driven along its own log


def assert_frames_equal(live, recorded) -> None:  # noqa: ANN001 (AgentFrame)
    for f in fields(live):
        a, b = getattr(live, f.name), getattr(recorded, f.name)
        same = np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b
        assert same, f"step {recorded.step}: {f.name} differs"


def test_every_scene_resolves_and_recuts_bit_for_bit(tiny_cache: SceneCache) -> None:
    synth = source_config(tiny_cache)
    camera = CameraModel.cam_f0(tiny_cache.manifest["image_width"])
    for token in tiny_cache.tokens:
        scene = tiny_cache.scene(token)
        ref, log, cutter = resolve(tiny_cache, token)
        assert (ref.step, ref.log_name) == (scene_step(scene), scene.log_name)
        assert ref.balanced  # every scene of this cache came from pass 1
        agent, window = match_ego(cutter, scene, ref.step)
        assert log.agent_names[agent] == ref.ego_id
        again, extra = cutter.cut(
            Candidate(agent, ref.step, window), 0, token, scene.predecessor_token,
            scene.log_name, synth["agent_radius_m"],
        )  # fmt: skip
        for f in fields(Scene):
            if f.name == "extras":  # the metric cache's fields, added after the cut
                continue
            a, b = getattr(scene, f.name), getattr(again, f.name)
            same = np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b
            assert same, f"scene {token}: {f.name} differs after the re-cut"
        images = render_frames(cutter, again, extra["patch"], camera)
        assert np.array_equal(images, tiny_cache.images(token)), token


def test_a_log_recorded_only_past_the_episode_is_the_whole_logs_head(
    tiny_cache: SceneCache,
) -> None:
    """resolve(..., seconds_after) records the simulation only that far past the scene: the
    same ego and step, every recorded row the whole log's, and enough rows for the episode."""
    import drift.closed_loop.provenance as provenance

    token = FOLLOWED
    provenance._last.clear()
    ref, log, cutter = resolve(tiny_cache, token)
    full_rows = {a: log.row_state[r].copy() for a, r in cutter.agent_rows.items()}
    full_steps = len(log.step_start) - 1
    provenance._last.clear()
    short_ref, short, short_cutter = resolve(tiny_cache, token, seconds_after=5.0)
    assert short_ref == ref
    assert len(short.step_start) - 1 == ref.step + 1 + 50 + 2 < full_steps  # 2: context rows
    n = short.step_start[-1]
    assert np.array_equal(short.row_state, log.row_state[:n])
    assert np.array_equal(short.row_agent, log.row_agent[:n])
    assert short.tl_states == log.tl_states[: len(short.tl_states)]
    agent = short.agent_names.index(ref.ego_id)
    track = short_cutter.rear_axle_track(agent)
    assert np.array_equal(track, cutter.rear_axle_track(agent)[: len(track)])
    assert np.array_equal(short.row_state[short_cutter.agent_rows[agent]],
                          full_rows[agent][: len(short_cutter.agent_rows[agent])])  # fmt: skip
    # the held short log serves a shorter request; a longer one re-simulates the whole log
    # (the log's scenes come in a run), which then serves every request
    assert resolve(tiny_cache, token, seconds_after=2.0)[1] is short
    whole = resolve(tiny_cache, token, seconds_after=8.0)[1]
    assert whole is not short and len(whole.step_start) - 1 == full_steps
    assert resolve(tiny_cache, token, seconds_after=30.0)[1] is whole


def test_a_log_resolves_with_the_pass_that_held_its_egos_first(
    tiny_cache: SceneCache, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A log's build pass is remembered: its next scene simulates that pass alone, so the
    scenes of a pass-2 log keep the held log instead of re-simulating pass 1 each time."""
    import drift.closed_loop.provenance as provenance

    seeds: list[int] = []  # the simulations _simulated was asked for
    real = provenance._simulated

    def counted(network, split, sim_seed, synth, stop_s=None):  # noqa: ANN001, ANN202
        seeds.append(sim_seed)
        return real(network, split, sim_seed, synth, stop_s)

    monkeypatch.setattr(provenance, "_simulated", counted)
    provenance._last.clear()
    ref = resolve(tiny_cache, FOLLOWED)[0]
    assert provenance._balanced_of[tiny_cache.scene(FOLLOWED).log_name] == ref.balanced
    provenance._balanced_of[ref.log_name] = not ref.balanced  # a wrong hint is tried first,
    seeds.clear()
    assert resolve(tiny_cache, FOLLOWED)[0] == ref  # and the log still resolves
    assert len(seeds) == 2 and seeds[0] != ref.sim_seed == seeds[1]
    seeds.clear()
    assert resolve(tiny_cache, FOLLOWED)[0] == ref  # the hint corrected: one simulation asked
    assert seeds == [ref.sim_seed]


def test_no_matching_ego_is_one_line(
    tiny_cache: SceneCache, monkeypatch: pytest.MonkeyPatch
) -> None:
    scene = tiny_cache.scene(FOLLOWED)
    moved = dataclasses.replace(scene, ego_states=scene.ego_states + 1e-9)
    monkeypatch.setattr(tiny_cache, "scene", lambda token: moved)
    with pytest.raises(DriftError, match="another SUMO version") as info:
        resolve(tiny_cache, FOLLOWED)
    assert "\n" not in str(info.value)


def test_cache_of_another_sumo_version_is_refused_up_front(
    tiny_cache: SceneCache, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The build's SUMO version (manifest "software") is checked before any re-simulation."""
    monkeypatch.setitem(tiny_cache.manifest, "software", {"sumo": "0.0.1"})
    with pytest.raises(DriftError, match=r"built with SUMO 0\.0\.1, this is SUMO \d") as info:
        resolve(tiny_cache, FOLLOWED)
    assert "\n" not in str(info.value) and "eclipse-sumo==0.0.1" in str(info.value)


@pytest.mark.parametrize(
    "name",
    [
        "log-2021.05.12.22.00.38_veh-35_01008_01518",  # a navsim log
        "synth-bs3d-test-s0-0000-0",  # index of four digits
        "synth-bs3d-dev-s0-00000-0",  # no such split
        "synth-bs3d-test-0-00000-0",  # seed without its s
        "",
    ],
)
def test_malformed_log_name_is_one_line(name: str) -> None:
    with pytest.raises(DriftError, match="only synth scenes") as info:
        parse_log_name(name)
    assert "\n" not in str(info.value)


def test_log_name_parses_from_the_right() -> None:
    name = parse_log_name("synth-my-net-val-s7-00012-3")
    assert (name.network, name.split, name.seed, name.index, name.attempt) == (
        "my-net", "val", 7, 12, 3,
    )  # fmt: skip


def test_live_frames_equal_the_log(tiny_cache: SceneCache) -> None:
    """Untouched, the live re-run is the recorded one: every agent and light, bit for bit."""
    synth = source_config(tiny_cache)
    ref, log, _ = resolve(tiny_cache, tiny_cache.tokens[0])
    with LiveSim(ref, synth, extra_s=5.0) as sim:
        for step in range(ref.step - 15, ref.step + 51, 5):  # the scene's window
            sim.step_to(step)
            frame = sim.frame()
            assert frame.step == step
            assert len(frame.names) > 1
            assert_frames_equal(frame, recorded_frame(log, step))
        with pytest.raises(DriftError, match="past"):
            sim.step_to(ref.step)
        with pytest.raises(DriftError, match="already open"):
            LiveSim(ref, synth, extra_s=5.0).start()
    with pytest.raises(DriftError, match="not open"):
        sim.frame()


def test_ego_driven_along_its_log_leaves_traffic_on_the_log(tiny_cache: SceneCache) -> None:
    """Placed at its logged rear-axle pose each step, the ego is where SUMO had it, and every
    other agent (its follower v8 included) stays exactly on its log (design §0: 0.0 m)."""
    ref, log, cutter = resolve(tiny_cache, FOLLOWED)
    ego = log.agent_names.index(ref.ego_id)
    rows = cutter.agent_rows[ego]
    track = cutter.rear_axle_track(ego)
    k = int(np.flatnonzero(log.row_step[rows] == ref.step)[0])
    with LiveSim(ref, source_config(tiny_cache), extra_s=REPLAY_STEPS / 10) as sim:
        sim.step_to(ref.step)
        sim.take_over(ref.ego_id)
        for n in range(1, REPLAY_STEPS + 1):
            sim.place(ref.ego_id, *track[k + n])
            sim.step()
            frame = sim.frame()
            front = frame.state[frame.names.index(ref.ego_id), :2]
            np.testing.assert_allclose(front, log.row_state[rows[k + n], :2], rtol=0, atol=1e-9)
            if sim.current_step % 5 == 0:
                assert "v8" in frame.names
                assert_frames_equal(
                    remove_from_frame(frame, ref.ego_id),
                    remove_from_frame(recorded_frame(log, sim.current_step), ref.ego_id),
                )


def test_follower_stops_behind_an_ego_held_still(tiny_cache: SceneCache) -> None:
    """Reactive traffic: the ego held at its pose, its follower (9 m/s, 19 m behind, still
    driving on in the log) brakes to a stop behind it without touching it."""
    import libsumo

    ref, log, cutter = resolve(tiny_cache, FOLLOWED)
    ego = log.agent_names.index(ref.ego_id)
    k = int(np.flatnonzero(log.row_step[cutter.agent_rows[ego]] == ref.step)[0])
    pose = cutter.rear_axle_track(ego)[k]
    hold = 100  # 10 s
    with LiveSim(ref, source_config(tiny_cache), extra_s=hold / 10) as sim:
        sim.step_to(ref.step)
        assert libsumo.vehicle.getFollower(ref.ego_id, 80.0)[0] == "v8"
        sim.take_over(ref.ego_id)
        for _ in range(hold):
            sim.place(ref.ego_id, *pose)
            sim.step()
            follower, gap = libsumo.vehicle.getFollower(ref.ego_id, 80.0)
            assert follower == "v8" and gap > 0.0  # never closer than touching
        frame = sim.frame()
    live = frame.state[frame.names.index("v8")]
    logged = recorded_frame(log, ref.step + hold)
    assert live[3] < 0.1  # stopped
    assert logged.state[logged.names.index("v8"), 3] > 5.0  # in the log it drives on
