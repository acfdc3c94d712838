"""The privileged BEV raster (drift/data/bev.py), the `bev` encoder, the planner-inputs contract
(camera models unchanged), its picture, and a real drift-train / drift-predict run on it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from drift.data.bev import (
    BEV_CHANNELS,
    CHANNEL,
    TRANSFUSER_SPEC,
    BevSpec,
    bev_path,
    ensure_bev_file,
    load_bev,
    rasterize,
)
from drift.data.cache import SceneCache
from drift.data.geometry import local_to_global
from drift.data.map import LANE, WALKWAY, Area, Lane, MapLayers
from drift.data.scene import AGENT_TYPES, CURRENT_FRAME
from drift.errors import DriftError
from tests.conftest import TINY_TRAIN, in_process

SPEC = BevSpec()  # 64 × 64 px, 1 m / px, 56 m ahead, 8 m behind, ±32 m
VEHICLE, PEDESTRIAN = AGENT_TYPES.index("vehicle"), AGENT_TYPES.index("pedestrian")


def rect(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def hand_scene(scene, agents: list[tuple[int, int, float, float]]):  # noqa: ANN001, ANN201
    """``scene`` (a real record: its ego pose, rotated in the map) with hand-made agents
    (frame, type, local x, local y), 4 m × 2 m boxes along the ego, and a hand-made map: the
    ego's lane (x −20 … 80 m, |y| ≤ 2 m, on the route) and a walkway at y 6 … 9 m."""
    origin = scene.ego_pose
    boxes = []
    for _, _, x, y in agents:
        cx, cy, heading = local_to_global(np.array([x, y, 0.0]), origin)
        boxes.append([cx, cy, heading, 4.0, 2.0, 1.5])
    centerline = local_to_global(np.array([[-20.0, 0.0], [80.0, 0.0]]), origin)
    lane = Lane("L1", "l1", LANE, "RB1", local_to_global(rect(-20, 80, -2, 2), origin),
                centerline, 13.9, 4.0)  # fmt: skip
    walk = Area("W1", "w1", WALKWAY, local_to_global(rect(-20, 80, 6, 9), origin))
    layers = MapLayers("hand", {"L1": lane}, {}, {"W1": walk})
    hand = dataclasses.replace(
        scene,
        agent_frame=np.array([a[0] for a in agents], np.int8),
        agent_track=np.arange(len(agents), dtype=np.int32),
        agent_type=np.array([a[1] for a in agents], np.int8),
        agent_box=np.array(boxes, np.float64).reshape(-1, 6),
        agent_velocity=np.zeros((len(agents), 2)),
        agent_tokens=[f"{i:016x}" for i in range(len(agents))],
        route_lane_ids=["L1"],
    )
    return hand, layers


def pixel(spec: BevSpec, x: float, y: float) -> tuple[int, int]:
    """(row, column) of local (x, y)."""
    col, row = spec.to_pixels(np.array([x, y])) + 0.5
    return int(np.floor(row)), int(np.floor(col))


def test_the_ego_lane_is_under_the_ego_and_boxes_land_ahead_and_left(
    tiny_cache: SceneCache,
) -> None:
    scene, layers = hand_scene(
        next(iter(tiny_cache)),
        [(CURRENT_FRAME, VEHICLE, 20.0, 0.0), (CURRENT_FRAME, VEHICLE, 0.0, 12.0),
         (CURRENT_FRAME, PEDESTRIAN, 10.0, -15.0)],
    )  # fmt: skip
    raster = rasterize(scene, layers, SPEC)
    assert raster.shape == (len(BEV_CHANNELS), 64, 64) and raster.dtype == np.uint8
    assert set(np.unique(raster)) <= {0, 1}
    row, col = SPEC.ego_pixel()
    assert (row, col) == (56, 32)  # near the bottom centre, forward up
    for name in ("road", "route", "centerline"):
        assert raster[CHANNEL[name], row, col] == 1, name
    assert raster[CHANNEL["walkways"], row, col] == 0
    assert raster[CHANNEL["walkways"], row, col - 7] == 1  # y = +7 m: left is left
    vehicles = raster[CHANNEL["vehicles"]]
    rows, cols = np.nonzero(vehicles)
    ahead = cols >= col - 1
    assert rows[ahead].max() < row - 15 and abs(cols[ahead].mean() - col) < 1.5  # up, centred
    left = ~ahead
    assert cols[left].max() < col - 9 and abs(rows[left].mean() - row) < 3  # left, level
    # two 4 m × 2 m boxes at 1 m / px: 8 px each, up to a row and a column more (OpenCV fills
    # the pixels its edges touch)
    assert 2 * 8 <= vehicles.sum() <= 2 * 5 * 3
    assert raster[CHANNEL["pedestrians"]][pixel(SPEC, 10.0, -15.0)] == 1  # right
    assert raster[CHANNEL["static_objects"]].sum() == 0


def test_no_future_agent_appears_and_history_frames_have_their_own_channels(
    tiny_cache: SceneCache,
) -> None:
    future = [(CURRENT_FRAME + f, VEHICLE, 10.0, 0.0) for f in (1, 2, 5)]
    scene, layers = hand_scene(next(iter(tiny_cache)), future)
    raster = rasterize(scene, layers, SPEC)
    agents = [CHANNEL[n] for n in BEV_CHANNELS if n.startswith("agents_")]
    boxes = [CHANNEL[n] for n in ("static_objects", "vehicles", "pedestrians")] + agents
    assert raster[boxes].sum() == 0  # only future frames hold an agent: nothing drawn
    past, _ = hand_scene(next(iter(tiny_cache)), [(0, VEHICLE, 30.0, 0.0)])
    raster = rasterize(past, layers, SPEC)
    assert raster[CHANNEL["agents_-1.5s"]][pixel(SPEC, 30.0, 0.0)] == 1
    assert raster[CHANNEL["vehicles"]].sum() == 0  # the current frame has no agent
    assert raster[CHANNEL["agents_-0.5s"]].sum() == 0


def test_resolution_and_extent_change_the_raster(tiny_cache: SceneCache) -> None:
    scene, layers = hand_scene(next(iter(tiny_cache)), [(CURRENT_FRAME, VEHICLE, 20.0, 0.0)])
    assert rasterize(scene, layers, TRANSFUSER_SPEC).shape == (len(BEV_CHANNELS), 128, 256)
    assert TRANSFUSER_SPEC.metres_per_pixel == (0.25, 0.25)  # navsim.md §5.1: 4 px / m
    small = BevSpec(height=32, width=48, ahead_m=40.0, behind_m=8.0, lateral_m=24.0)
    raster = rasterize(scene, layers, small)
    assert raster.shape == (len(BEV_CHANNELS), 32, 48)
    assert raster[CHANNEL["vehicles"]][pixel(small, 20.0, 0.0)] == 1
    assert small.metres_per_pixel == (1.5, 1.0) and small.ego_pixel() == (26, 24)
    with pytest.raises(DriftError, match="behind_m"):
        BevSpec(behind_m=-1.0)


def test_the_bev_file_is_made_once_per_spec_and_served_as_floats(
    tiny_cache: SceneCache, derived_cache: Path
) -> None:
    from drift.model.pca import TrajectoryPCA
    from drift.train.data import SceneDataset

    spec = BevSpec(height=16, width=20)
    path = ensure_bev_file(tiny_cache.root, spec, progress=False)
    assert path == bev_path(tiny_cache.root) and path.is_relative_to(derived_cache)
    stamp = path.stat().st_mtime_ns
    assert ensure_bev_file(tiny_cache.root, spec, progress=False).stat().st_mtime_ns == stamp
    rasters = load_bev(tiny_cache.root, spec, progress=False)
    scene = tiny_cache.scene(tiny_cache.tokens[3])
    assert np.array_equal(
        rasters.get(scene.token), rasterize(scene, tiny_cache.map(scene.map_name), spec)
    )
    pca = TrajectoryPCA.fit(np.random.default_rng(0).normal(size=(40, 8, 2)))
    dataset = SceneDataset(tiny_cache.root, pca, progress=False, inputs={"bev": spec})
    item = dataset[3]
    assert "frames" not in item and item["bev"].dtype == torch.float32
    assert item["bev"].shape == (len(BEV_CHANNELS), 16, 20)
    assert torch.equal(item["bev"], torch.from_numpy(rasters.get(scene.token)).float())
    assert load_bev(tiny_cache.root, BevSpec(), progress=False).get(scene.token).shape[1:] == (
        64,
        64,
    )
    assert path.stat().st_mtime_ns != stamp  # another spec: recomputed
    with pytest.raises(DriftError, match="lidar"):
        SceneDataset(tiny_cache.root, pca, progress=False, inputs={"lidar": None})


def test_planner_inputs_follow_the_encoder() -> None:
    from drift.config import load_config
    from drift.model.build import planner_class

    for profile in ("smoke", "cpu"):
        cfg = load_config(profile, ["model.encoder.name=bev"])
        assert planner_class(cfg).inputs(cfg.model) == {"bev": BevSpec()}
    cfg = load_config("smoke", ["model.encoder.name=bev", "model.encoder.args.bev.height=32"])
    assert planner_class(cfg).inputs(cfg.model)["bev"].height == 32
    assert planner_class(load_config("smoke")).inputs(load_config("smoke").model) == {
        "frames": None
    }
    cfg = load_config("smoke", ["model.planner=ego_mlp"])
    assert planner_class(cfg).inputs(cfg.model) == {}


# recorded with the code before the inputs contract (git 5a96dc9): a smoke DriftPlanner's
# forward on a fixed batch, and the profiles' config hashes
GOLDEN_TRAJECTORY_SUM = -6.34275872586295
GOLDEN_PROPOSALS_ABS_SUM = 71.53736356087029
GOLDEN_FIRST_POSE = [3.738574504852295, 1.5985324382781982, -0.7466028928756714]
# issue 18 changed smoke and cpu on purpose (data.synth.baseline_spacing_m: dense map baselines
# change the scenes; they were 9bcebbe23111 and 43d73ba221d6); paper (navsim) is unchanged
GOLDEN_HASHES = {"smoke": "8e3c59f456d0", "cpu": "41c0d03528b3", "paper": "cf6f1063c6f0"}


def test_camera_models_and_config_hashes_are_unchanged() -> None:
    from drift.config import load_config
    from drift.experiments.runs import config_hash
    from drift.model.build import build_model
    from drift.model.pca import TrajectoryPCA

    assert {p: config_hash(load_config(p)) for p in GOLDEN_HASHES} == GOLDEN_HASHES
    cfg = load_config("smoke")
    pca = TrajectoryPCA.fit(np.random.default_rng(0).normal(size=(40, 8, 2)) * 3.0)
    torch.manual_seed(0)
    model = build_model(cfg, pca).eval()
    g = torch.Generator().manual_seed(1)
    batch = {"frames": torch.rand(2, 4, 3, 36, 64, generator=g), "command": torch.eye(4)[:2],
             "ego": torch.tensor([[8.0, 0, 0.5, 0], [3.0, 0.1, 0, 0]])}  # fmt: skip
    noise = torch.randn(2, 3, model.noise_dim, generator=g)
    with torch.no_grad():
        out = model(batch, torch.full((2, 3), 0.5), noise)
    assert float(out["trajectory"].double().sum()) == pytest.approx(GOLDEN_TRAJECTORY_SUM, abs=1e-4)
    assert float(out["p"].double().abs().sum()) == pytest.approx(GOLDEN_PROPOSALS_ABS_SUM, abs=1e-4)
    np.testing.assert_allclose(out["trajectory"][0, 0].numpy(), GOLDEN_FIRST_POSE, atol=1e-5)


def test_show_writes_the_bev_raster_png(tiny_cache: SceneCache, tmp_path: Path) -> None:
    out = tmp_path / "bev.png"
    result = in_process(
        "drift.cli.data", "show", str(tiny_cache.root), "--out", str(tmp_path / "scene.png"),
        "--bev", str(out),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    assert out.read_bytes().startswith(b"\x89PNG") and str(out) in result.stdout


def test_drift_train_and_predict_with_the_bev_encoder(
    drt_cache: SceneCache, tiny_cache: SceneCache, tmp_path: Path
) -> None:
    run = tmp_path / "run"
    train = in_process(
        "drift.cli.train", "--profile", "smoke", "--scenes", str(drt_cache.root), "--out",
        str(run), "--no-progress",
        *[f"--set={o}" for o in [*TINY_TRAIN, "train.limit_train_batches=1", "train.stage1_epochs=1",
                                  "train.stage2_epochs=1", "model.encoder.name=bev"]],
    )  # fmt: skip
    assert train.returncode == 0, train.stderr[-3000:]
    weights = torch.load(run / "checkpoints" / "model.pt", weights_only=True)
    assert any(k.startswith("encoder.backbone.") for k in weights)
    out = tmp_path / "predictions.npz"
    predict = in_process(
        "drift.cli.predict", "--checkpoint", str(run), "--scenes", str(tiny_cache.root),
        "--out", str(out), "--no-progress",
    )  # fmt: skip
    assert predict.returncode == 0, predict.stderr[-3000:]
    with np.load(out) as predictions:
        assert predictions["poses"].shape == (len(tiny_cache), 8, 3)
        assert np.isfinite(predictions["poses"]).all()
