"""NAVSIM conventions of the adapter: quaternion yaw, scene filters, log checks, windows."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from drift.data.navsim.formats import (
    global_to_local_boxes,
    local_to_global_boxes,
    quaternion_of_yaw,
    yaw_of_quaternion,
)
from drift.data.navsim.logs import SceneFilter, load_filter, load_log, scene_windows, write_filter
from drift.errors import CacheError, DriftError


def test_yaw_matches_pyquaternion() -> None:
    """navsim.md §1.2: NAVSIM's yaw is pyquaternion's yaw_pitch_roll[0], bit for bit."""
    pyquaternion = pytest.importorskip("pyquaternion")
    rng = np.random.default_rng(0)
    for q in rng.normal(size=(500, 4)):
        for scale in (1.0 / np.linalg.norm(q), 1.0):  # unit and non-unit (normalised first)
            v = q * scale
            assert yaw_of_quaternion(v) == pyquaternion.Quaternion(*v).yaw_pitch_roll[0]


def test_yaw_normalises_as_pyquaternion_near_its_tolerance() -> None:
    """pyquaternion normalises when |1 - sum of squares| >= 1e-14 (Quaternion.is_unit), i.e. a
    norm off by about 5e-15 already: quaternions scaled to just inside and outside decode alike."""
    pyquaternion = pytest.importorskip("pyquaternion")
    rng = np.random.default_rng(3)
    for q in rng.normal(size=(300, 4)):
        for excess in (0.6e-14, 0.9e-14, 1.2e-14, 1.6e-14, -1.2e-14):
            v = q / np.linalg.norm(q) * np.sqrt(1 + excess)
            assert yaw_of_quaternion(v) == pyquaternion.Quaternion(*v).yaw_pitch_roll[0]


def test_quaternion_of_yaw_decodes_exactly_almost_always() -> None:
    pyquaternion = pytest.importorskip("pyquaternion")
    headings = np.random.default_rng(1).uniform(-np.pi, np.pi, 2000)
    near = np.pi / 2 * np.sign(headings[:500]) + np.random.default_rng(4).normal(0, 0.05, 500)
    exact = {"uniform": 0, "near ±π/2": 0}
    for name, values in (("uniform", headings), ("near ±π/2", near)):
        for h in values:
            q, ok = quaternion_of_yaw(float(h))
            # within pyquaternion's unit tolerance, with margin: NAVSIM decodes it unnormalised
            assert abs(1 - float(q @ q)) < 8e-15 and pyquaternion.Quaternion(*q).is_unit()
            assert abs(yaw_of_quaternion(q) - h) <= 4.5e-16
            exact[name] += ok and yaw_of_quaternion(q) == h
    assert exact["uniform"] / len(headings) > 0.998  # measured 20k: 21 missed (121 at 8 ulps)
    assert exact["near ±π/2"] / len(near) > 0.95  # measured 10k within 0.05 rad: 269 (1324)


def test_headings_the_drt_test_scenes_need_decode_exactly() -> None:
    # ego headings near -π/2 and π/2 of the round trip's DRT test scenes that came back 1 ulp
    # off (the search over w and z around (cos h/2, sin h/2) misses them: the decoded yaw
    # hardly depends on w there); solving for w finds exact quaternions
    for h in (-1.5847154574951643, -1.6233809833073003, 1.5909538718038319):
        q, ok = quaternion_of_yaw(h)
        assert ok and yaw_of_quaternion(q) == h


def test_box_transform_inverts() -> None:
    rng = np.random.default_rng(2)
    pose = np.array([1234.5, -987.25, 2.5])
    boxes = np.column_stack([rng.uniform(1100, 1300, 50), rng.uniform(-1100, -900, 50)])
    boxes = np.column_stack([boxes, rng.uniform(-np.pi, np.pi, 50)])
    back = local_to_global_boxes(global_to_local_boxes(boxes, pose), pose)
    np.testing.assert_allclose(back, boxes, atol=1e-12)


def test_filter_round_trip_and_errors(tmp_path: Path) -> None:
    path = tmp_path / "test.yaml"
    write_filter(path, ["a" * 16, "b" * 16], ["log1"])
    filt = load_filter(str(path))
    assert filt.tokens == {"a" * 16, "b" * 16} and filt.log_names == ("log1",)
    assert (filt.interval, filt.has_route) == (1, True)
    cases = {
        "num_history_frames: 4\nnum_future_frames: 8\n": "8 future",
        "tokens: [x]\nmax_scenes: 3\n": "max_scenes",
        "frobnicate: 1\n": "frobnicate",
        "- just a list\n": "mapping",
        "tokens: [unclosed\n": "not a readable",
    }
    for text, needle in cases.items():
        with pytest.raises(DriftError, match=needle) as err:
            load_filter(_mk(tmp_path, needle, text))
        assert "\n" not in str(err.value)
    with pytest.raises(DriftError, match="no such scene-filter"):
        load_filter(str(tmp_path / "absent.yaml"))


def _mk(tmp_path: Path, name: str, text: str) -> str:
    path = tmp_path / f"{name.replace(' ', '_')}.yaml"
    path.write_text(text)
    return str(path)


def _frame(token: str, route: bool = True) -> dict:
    return {
        "token": token,
        "timestamp": 0,
        "log_name": "log",
        "scene_token": "s",
        "map_location": "m",
        "roadblock_ids": ["1"] if route else [],
        "lidar_path": "",
        "ego2global_translation": [0, 0, 0],
        "ego2global_rotation": [1, 0, 0, 0],
        "ego_dynamic_state": [0, 0, 0, 0],
        "driving_command": [0, 1, 0, 0],
        "traffic_lights": [],
        "cams": {},
    }


def test_windows_follow_navsim_scene_construction() -> None:
    """navsim.md §1.3: windows of 14 every interval; no route or unlisted token → dropped."""
    frames = [_frame(f"{i:016x}", route=i != 5) for i in range(20)]
    assert scene_windows(frames, SceneFilter(frame_interval=1)) == [0, 1, 3, 4, 5, 6]
    assert scene_windows(frames, SceneFilter()) == [0]  # non-overlapping: 0, 14 (too short)
    only = SceneFilter(frame_interval=1, tokens=frozenset({f"{6:016x}"}))
    assert scene_windows(frames, only) == [3]
    assert scene_windows(frames, SceneFilter(frame_interval=1, has_route=False)) == list(range(7))


def test_log_errors_name_the_file(tmp_path: Path) -> None:
    path = tmp_path / "log.pkl"
    frame = _frame("0" * 16)
    del frame["ego2global_rotation"]
    path.write_bytes(pickle.dumps([frame]))
    with pytest.raises(CacheError, match="ego2global_rotation") as err:
        load_log(path)
    assert str(path) in str(err.value)
    path.write_bytes(pickle.dumps({"not": "a list"}))
    with pytest.raises(CacheError, match="list of per-frame dicts"):
        load_log(path)
    path.write_bytes(pickle.dumps([_frame("0" * 16)])[:10])
    with pytest.raises(CacheError, match="unreadable log pickle"):
        load_log(path)
