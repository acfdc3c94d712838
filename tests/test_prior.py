"""The unconditional prior (paper §IV-A): admissibility, exclusion, FPS spread, padding, reuse."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import shapely
from scipy.spatial.distance import pdist

import drift.data.prior.build as prior_module
from drift.cli import run
from drift.cli.data import main
from drift.data.cache import SceneCache
from drift.data.geometry import local_to_global
from drift.data.prior.build import ego_runs, ensure_prior
from drift.data.prior.file import load_prior, prior_path
from drift.data.prior.selection import (
    NUM_PRIOR_TRAJECTORIES,
    PriorParams,
    TiledArea,
    admissible_mask,
    candidate_indices,
    farthest_point_sampling,
    select_prior,
)
from drift.errors import CacheError

# pytest-xdist (pyproject.toml): the module on one worker, its DRT prior computed once
pytestmark = pytest.mark.xdist_group("test_prior")


def _copy(cache: SceneCache, dest: Path) -> Path:
    """A private copy of a session cache (a test that edits its manifest edits only its own)."""
    shutil.copytree(cache.root, dest)
    return dest


@pytest.fixture(scope="module")
def drt_prior(drt_cache: SceneCache, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The 30-scene DRT train cache with its prior (pool = itself)."""
    root = _copy(drt_cache, tmp_path_factory.mktemp("prior") / "train")
    ensure_prior(root, progress=False)
    return root


def _area(cache: SceneCache, map_name: str) -> shapely.Geometry:
    area = cache.map(map_name).drivable_area()
    shapely.prepare(area)
    return area


def test_every_stored_trajectory_is_inside_the_drivable_area(drt_prior: Path) -> None:
    cache, prior = SceneCache(drt_prior), load_prior(drt_prior)
    assert len(prior) == len(cache) and prior.trajectories.shape[1:] == (32, 8, 2)
    assert prior.count.max() > 0
    area = _area(cache, "DRT")  # independent check: the untiled union, one contains_xy
    for scene in cache:
        trajectories, count = prior.get(scene.token)
        world = local_to_global(trajectories[:count].astype(np.float64), scene.ego_pose)
        assert shapely.contains_xy(area, world[..., 0], world[..., 1]).all(), scene.token


def test_own_expert_and_ego_run_never_in_the_set(drt_prior: Path) -> None:
    cache, prior = SceneCache(drt_prior), load_prior(drt_prior)
    scenes = list(cache)
    successors = {s.predecessor_token: s.token for s in scenes if s.predecessor_token}
    assert successors, "the fixture should hold runs of consecutive scenes"
    for scene in scenes:
        row = prior.row(scene.token)
        sources = set(prior.pool_tokens[prior.source_index[row, : prior.count[row]]])
        run_tokens = {scene.token, scene.predecessor_token, successors.get(scene.token, "")}
        assert not sources & run_tokens
        own = scene.human_trajectory()[:, :2]
        trajectories, count = prior.get(scene.token)
        assert not np.any(np.all(np.isclose(trajectories[:count], own, atol=1e-6), axis=(1, 2)))


def test_count_mask_and_padding(drt_prior: Path) -> None:
    prior = load_prior(drt_prior)
    k = NUM_PRIOR_TRAJECTORIES
    # the 30-scene pool minus the scene's own run leaves < 32 candidates: every set is padded
    assert prior.meta["stats"]["short"] == len(prior)
    np.testing.assert_array_equal(prior.count, np.minimum(prior.admissible, k))
    np.testing.assert_array_equal(prior.mask, np.arange(k) < prior.count[:, None])
    for row, count in enumerate(prior.count):
        kept = prior.source_index[row, :count]
        assert len(set(kept)) == count  # the distinct picks come first
        np.testing.assert_array_equal(prior.source_index[row], np.resize(kept, k))


def test_no_admissible_candidate_gives_count_zero() -> None:
    area = TiledArea(shapely.box(-5.0, -5.0, 50.0, 5.0))
    off_road = np.zeros((3, 8, 2), dtype=np.float32)
    off_road[:, :, 1] = np.linspace(2.0, 40.0, 8)  # straight to the left, off the strip
    rows, count, admissible = select_prior(
        off_road, np.arange(3), np.zeros(3), area, PriorParams(), np.random.default_rng(0)
    )
    assert count == 0 and admissible == 0 and (rows == -1).all()


def test_off_road_trajectory_is_rejected() -> None:
    # an L-shaped road: along global +y from the ego, then a notch cut out beside it
    road = shapely.union(
        shapely.box(95.0, 40.0, 105.0, 200.0), shapely.box(95.0, 40.0, 160.0, 60.0)
    )
    area = TiledArea(road, tile_m=8.0)  # small tiles: points cross many tile edges
    ego = np.array([100.0, 50.0, np.pi / 2])  # heading north: local +x is global +y
    t = np.linspace(1.0, 8.0, 8)
    straight = np.stack([5 * t, 0 * t], -1)  # global (100, 55 … 90): on the north-south road
    leaves = straight.copy()
    leaves[6:, 1] = 12.0  # the last two 12 m to the left (global x = 88): off
    excursion = straight.copy()
    excursion[3, 1] = -20.0  # one waypoint 20 m to the right (global x = 120, y = 70): off
    turn = np.stack([np.full(8, 2.0), -7.0 * t], -1)  # right along the east arm: on
    candidates = np.stack([straight, leaves, excursion, turn]).astype(np.float32)
    np.testing.assert_array_equal(
        admissible_mask(candidates, ego, area), [True, False, False, True]
    )


def test_midpoints_reject_a_corner_cut() -> None:
    road = shapely.Polygon([(0, -3), (30, -3), (30, 27), (24, 27), (24, 3), (0, 3)])  # a bend
    area = TiledArea(road)
    corner = np.array([[[2, 0], [10, 0], [20, 0], [27, 0], [27, 10], [27, 20], [27, 25], [27, 26]]])
    cut = np.array([[[2, 0], [6, 0], [10, 0], [16, 0], [26, 14], [27, 20], [27, 25], [27, 26]]])
    # every waypoint of ``cut`` is on the road; the midpoint (21, 7) of 16,0 → 26,14 is not
    both = np.concatenate([corner, cut]).astype(np.float32)
    pose = np.zeros(3)
    np.testing.assert_array_equal(admissible_mask(both, pose, area), [True, True])
    np.testing.assert_array_equal(admissible_mask(both, pose, area, midpoints=True), [True, False])


def test_tiled_area_agrees_with_contains_xy(drt_cache: SceneCache) -> None:
    area = drt_cache.map("DRT").drivable_area()
    tiled = TiledArea(area)
    rng = np.random.default_rng(0)
    x0, y0, x1, y1 = area.bounds
    x, y = rng.uniform(x0 - 50, x1 + 50, 20000), rng.uniform(y0 - 50, y1 + 50, 20000)
    x[:2000] = tiled.x0 + tiled.tile_m * rng.integers(0, tiled.n, 2000)  # exactly on tile edges
    shapely.prepare(area)
    np.testing.assert_array_equal(tiled.contains(x, y), shapely.contains_xy(area, x, y))


def test_fps_spreads_more_than_random_subsets(drt_prior: Path) -> None:
    cache = SceneCache(drt_prior)
    scenes = list(cache)
    experts = np.stack([s.human_trajectory()[:, :2] for s in scenes])
    area = TiledArea(cache.map("DRT").drivable_area())
    rng, k, checked = np.random.default_rng(0), 6, 0
    for scene in scenes:
        pool = experts[admissible_mask(experts, scene.ego_pose, area)].reshape(-1, 16)
        if len(pool) < 2 * k:
            continue
        chosen = pdist(pool[farthest_point_sampling(pool.astype(np.float64), k, rng)]).min()
        random = [pdist(pool[rng.choice(len(pool), k, replace=False)]).min() for _ in range(100)]
        assert chosen >= np.percentile(random, 90)
        checked += 1
    assert checked >= 5


def test_candidates_exclude_and_cap() -> None:
    rng = np.random.default_rng(0)
    excluded = np.array([3, 4, 5])
    capped = candidate_indices(rng, 1000, excluded, 64)
    assert len(capped) == 64 and not np.isin(capped, excluded).any()
    assert len(np.unique(capped)) == 64
    small = candidate_indices(rng, 10, excluded, 64)
    np.testing.assert_array_equal(small, [0, 1, 2, 6, 7, 8, 9])


def test_ego_runs_follow_predecessor_chains() -> None:
    runs = ego_runs(["a", "b", "c", "d", "e"], ["", "a", "b", "", "x"])
    assert runs["a"] == runs["b"] == runs["c"]
    assert len({runs["a"], runs["d"], runs["e"]}) == 3


def test_reuse_then_recompute_after_hash_or_parameter_change(
    tiny_cache: SceneCache, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, derived_cache: Path
) -> None:
    root = _copy(tiny_cache, tmp_path / "test")
    path = ensure_prior(root, progress=False)
    assert path == derived_cache / tiny_cache.content_hash / "prior.npz" == prior_path(root)
    assert not (root / "prior.npz").exists()  # the scene cache is input: never written to
    first = load_prior(root)
    assert first.meta["scenes_hash"] == tiny_cache.content_hash
    calls: list[tuple] = []
    build = prior_module.build_prior
    monkeypatch.setattr(prior_module, "build_prior", lambda *a: calls.append(a) or build(*a))
    assert ensure_prior(root, progress=False) == path and not calls  # reused
    ensure_prior(root, seed=1, progress=False)  # other parameters
    assert len(calls) == 1 and load_prior(root).meta["params"]["seed"] == 1
    # as a rebuild with other content would (the manifest's hash cannot be edited: it is
    # checked against the files' hashes)
    opened = SceneCache.__init__

    def other_content(self: SceneCache, root: Path) -> None:
        opened(self, root)
        self.manifest = {**self.manifest, "content_hash": "0" * 64}

    monkeypatch.setattr(SceneCache, "__init__", other_content)
    with pytest.raises(CacheError, match="no prior"):  # other content: another file
        load_prior(root)
    prior_path(root).parent.mkdir(parents=True)
    shutil.copy(path, prior_path(root))  # a prior of the old content where the new one belongs
    with pytest.raises(CacheError, match="another cache content"):
        load_prior(root)
    ensure_prior(root, seed=1, progress=False)
    assert len(calls) == 2 and load_prior(root).meta["scenes_hash"] == "0" * 64


def test_workers_give_the_same_prior(
    drt_prior: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = _copy(SceneCache(drt_prior), tmp_path / "train")
    monkeypatch.setattr(prior_module, "CHUNK_SCENES", 12)  # 3 tasks, so the pool is used
    prior_module.build_prior(root, workers=2, progress=False)
    parallel, serial = load_prior(root), load_prior(drt_prior)
    np.testing.assert_array_equal(parallel.trajectories, serial.trajectories)
    np.testing.assert_array_equal(parallel.count, serial.count)


def test_cli_prints_summary_and_exits_2_on_bad_path(
    tiny_cache: SceneCache, drt_cache: SceneCache, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    root = _copy(tiny_cache, tmp_path / "test")
    png = tmp_path / "prior.png"
    args = ["prior", "--scenes", str(root), "--pool", str(drt_cache.root), "--no-progress"]
    assert run(main, [*args, "--png", str(png)]) == 0
    line, figure = capsys.readouterr().out.strip().splitlines()
    assert "20 scenes" in line and "pool 30" in line and "for 100k scenes" in line
    assert figure == str(png) and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert load_prior(root).meta["pool_hash"] == drt_cache.content_hash
    assert run(main, ["prior", "--scenes", str(tmp_path / "missing"), "--no-progress"]) == 2
    assert "not a scene cache" in capsys.readouterr().err
    assert run(main, ["prior", "--scenes", str(root), "--pool", str(tmp_path / "nope")]) == 2
