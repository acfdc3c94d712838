"""Drivable-boundary segments (drift.data.drivable): geometry, kinds, the per-cache road file."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

import drift.data.drivable as drivable
from drift.data.cache import SceneCache
from drift.data.drivable import (
    KIND_BOUNDARY,
    KIND_CLIP,
    ROAD_FILE,
    collate_segments,
    drivable_segments,
    ensure_road_file,
    load_road_file,
    road_geometry,
    road_path,
)
from drift.data.geometry import local_to_global
from drift.data.map import ROADBLOCK, MapLayers, Roadblock
from drift.errors import CacheError, DriftError

BOX = (-30.0, 100.0, -60.0, 60.0)


def crossing_inside(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Even-odd test in numpy (the loss's torch version is tested in test_losses_physical)."""
    px, py = points[:, 0:1], points[:, 1:2]
    ax, ay, bx, by = segments.T.astype(np.float64)
    straddles = (ay > py) != (by > py)
    crossing_x = ax + (py - ay) * (bx - ax) / np.where(straddles, by - ay, 1.0)
    return (straddles & (px < crossing_x)).sum(axis=1) % 2 == 1


def local_road(scene, rings_local: list[np.ndarray]) -> MapLayers:
    """A map whose roadblocks are the given local-frame rings, placed at the scene's ego."""
    roadblocks = {
        str(i): Roadblock(str(i), f"rb{i}", ROADBLOCK, local_to_global(ring, scene.ego_pose), [])
        for i, ring in enumerate(rings_local)
    }
    return MapLayers("hand", {}, roadblocks, {})


def rect(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def test_a_road_longer_than_the_box_is_closed_by_clip_edges(tiny_cache: SceneCache) -> None:
    scene = next(iter(tiny_cache))
    layers = local_road(scene, [rect(-10.0, 250.0, -5.0, 5.0)])  # runs out of the box ahead
    segments, kind = drivable_segments(scene, layers, BOX)
    assert segments.dtype == np.float32 and kind.dtype == np.int8
    assert sorted(kind.tolist()) == [KIND_BOUNDARY] * 3 + [KIND_CLIP]
    clip = segments[kind == KIND_CLIP][0]
    np.testing.assert_allclose(clip[[0, 2]], [100.0, 100.0], atol=1e-3)  # the box's front side
    np.testing.assert_allclose(sorted(clip[[1, 3]]), [-5.0, 5.0], atol=1e-3)
    boundary = segments[kind == KIND_BOUNDARY]
    assert np.all(boundary[:, [0, 2]] <= 100.0 + 1e-3)  # cut to the box
    points = np.array([[0.0, 0.0], [99.0, 0.0], [50.0, 6.0], [-20.0, 0.0]])
    assert crossing_inside(points, segments).tolist() == [True, True, False, False]


def test_a_hole_gives_its_own_ring(tiny_cache: SceneCache) -> None:
    scene = next(iter(tiny_cache))
    # two roadblocks around a block: a U-shape plus a closing bar leave a hole [10, 20] × [-5, 5];
    # the bar's corners (20, ±5) lie on the U's edges, so after the frame change the union keeps a
    # round-off seam there unless drivable_segments closes it (it would add 20 m of boundary)
    ring_a = np.array(
        [[0, -10], [30, -10], [30, -5], [10, -5], [10, 5], [30, 5], [30, 10], [0, 10]]
    )
    ring_b = rect(20.0, 30.0, -5.0, 5.0)
    segments, kind = drivable_segments(scene, local_road(scene, [ring_a, ring_b]), BOX)
    assert np.all(kind == KIND_BOUNDARY)  # everything is inside the box
    length = np.hypot(segments[:, 2] - segments[:, 0], segments[:, 3] - segments[:, 1]).sum()
    assert length == pytest.approx(2 * (30 + 20) + 2 * (10 + 10), abs=1e-3)  # outer + hole
    points = np.array([[5.0, 0.0], [15.0, 0.0], [25.0, 0.0], [35.0, 0.0]])
    assert crossing_inside(points, segments).tolist() == [True, False, True, False]


def test_no_drivable_area_gives_no_segments(tiny_cache: SceneCache) -> None:
    scene = next(iter(tiny_cache))
    far = local_road(scene, [rect(500.0, 520.0, -5.0, 5.0)])  # outside the query radius
    for layers in (far, MapLayers("empty", {}, {}, {})):
        segments, kind = drivable_segments(scene, layers, BOX)
        assert segments.shape == (0, 4) and kind.shape == (0,)


def test_too_many_segments_are_simplified_and_recorded(tiny_cache: SceneCache) -> None:
    scene = next(iter(tiny_cache))
    angles = np.linspace(0.0, 2.0 * np.pi, 400, endpoint=False)
    circle = np.stack([40.0 + 20.0 * np.cos(angles), 20.0 * np.sin(angles)], axis=1)
    layers = local_road(scene, [circle])
    exact = road_geometry(scene, layers, BOX, max_segments=1024)
    assert len(exact.kind) == 400 and exact.tolerance == 0.0
    small = road_geometry(scene, layers, BOX, max_segments=64)
    assert 4 <= len(small.kind) <= 64 and small.tolerance > 0.0
    with pytest.raises(DriftError, match="max_segments"):
        road_geometry(scene, layers, BOX, max_segments=2)


def test_a_box_without_the_ego_is_refused(tiny_cache: SceneCache) -> None:
    scene = next(iter(tiny_cache))
    with pytest.raises(DriftError, match="x_min < 0 < x_max"):
        drivable_segments(scene, tiny_cache.map(scene.map_name), (10.0, 100.0, -60.0, 60.0))


def test_expert_waypoints_lie_inside_the_real_drivable_area(tiny_cache: SceneCache) -> None:
    inside, kinds = [], set()
    for scene in tiny_cache:
        segments, kind = drivable_segments(scene, tiny_cache.map(scene.map_name))
        assert len(kind) > 0 and np.isfinite(segments).all()
        assert (
            segments[:, [0, 2]].min() >= BOX[0] - 1e-3
            and segments[:, [0, 2]].max() <= BOX[1] + 1e-3
        )
        kinds.update(kind.tolist())
        inside.extend(crossing_inside(scene.human_trajectory()[:, :2], segments))
    assert np.mean(inside) >= 0.95  # curated scenes: the human stays on the road
    assert kinds == {KIND_BOUNDARY, KIND_CLIP}  # the real network runs out of the box


def test_collate_pads_with_kind_zero() -> None:
    a = (np.ones((3, 4), np.float32), np.array([1, 1, 2], np.int8))
    b = (np.zeros((0, 4), np.float32), np.zeros(0, np.int8))
    segments, kind = collate_segments([a, b])
    assert segments.shape == (2, 3, 4) and segments.dtype == np.float32
    assert kind.tolist() == [[1, 1, 2], [0, 0, 0]] and kind.dtype == np.int8
    segments, kind = collate_segments([b])
    assert segments.shape == (1, 1, 4) and kind.tolist() == [[0]]


def test_road_file_is_reused_then_recomputed_when_the_cache_changes(
    tiny_cache: SceneCache, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, derived_cache: Path
) -> None:
    root = tmp_path / "cache"
    shutil.copytree(tiny_cache.root, root)
    path = ensure_road_file(root, progress=False)
    assert path == derived_cache / tiny_cache.content_hash / ROAD_FILE == road_path(root)
    assert not (root / ROAD_FILE).exists()  # the scene cache is input: never written to
    road = load_road_file(root)
    assert len(road) == len(tiny_cache)
    scene = tiny_cache.scene(tiny_cache.tokens[3])
    expected = drivable_segments(scene, tiny_cache.map(scene.map_name))
    for got, want in zip(road.get(scene.token), expected, strict=True):
        np.testing.assert_array_equal(got, want)
    assert road.simplify_tolerance(scene.token) == 0.0
    assert SceneCache(root).verify() == []

    calls = []
    original = drivable.road_geometry
    monkeypatch.setattr(
        drivable, "road_geometry", lambda *a, **k: calls.append(1) or original(*a, **k)
    )
    stamp = path.stat().st_mtime_ns
    assert ensure_road_file(root, progress=False) == path
    assert calls == [] and path.stat().st_mtime_ns == stamp  # reused as it is

    # as a rebuild with other content would (the manifest's hash cannot be edited: it is
    # checked against the files' hashes)
    opened = SceneCache.__init__

    def other_content(self: SceneCache, root: Path) -> None:
        opened(self, root)
        self.manifest = {**self.manifest, "content_hash": "0" * 64}

    monkeypatch.setattr(SceneCache, "__init__", other_content)
    with pytest.raises(CacheError, match="no road file"):  # other content, another file
        load_road_file(root)
    stale = road_path(root)
    stale.parent.mkdir(parents=True)
    shutil.copy(path, stale)  # a file of the old content where the new one belongs
    with pytest.raises(CacheError, match="another cache content"):
        load_road_file(root)
    ensure_road_file(root, progress=False)
    assert len(calls) == len(tiny_cache)  # recomputed, every scene
    assert load_road_file(root).content_hash == "0" * 64

    ensure_road_file(root, progress=False, box=(-20.0, 80.0, -40.0, 40.0))  # another window
    assert len(calls) == 2 * len(tiny_cache)
    with pytest.raises(CacheError, match="no road segments"):
        load_road_file(root).get("not-a-token")


def test_missing_road_file_says_how_to_make_it(
    tiny_cache: SceneCache, tmp_path: Path, derived_cache: Path
) -> None:
    root = tmp_path / "cache"
    shutil.copytree(tiny_cache.root, root)
    with pytest.raises(CacheError, match="ensure_road_file"):
        load_road_file(root)
