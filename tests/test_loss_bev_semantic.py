"""The bev_semantic auxiliary loss (components/losses/bev_semantic.py): it learns on a fixed batch
and trains the encoder, its head is optimized and checkpointed but not in model.pt, the batch
gets the raster target while the camera encoder reads frames, a real drift-train with it, and
the default configs' hashes unchanged."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch

from drift.data.bev import BevSpec
from drift.data.cache import SceneCache
from drift.errors import DriftError
from tests.conftest import TINY_TRAIN, in_process
from tests.test_bev import GOLDEN_HASHES

ON = "losses.stage2_weights.bev_semantic=1.0"


def _module(overrides: list[str]):  # noqa: ANN202
    from drift.config import load_config
    from drift.model.pca import TrajectoryPCA
    from drift.train.module import PlannerModule

    cfg = load_config("smoke", overrides)
    pca = TrajectoryPCA.fit(np.random.default_rng(0).normal(size=(40, 8, 2)) * 3.0)
    torch.manual_seed(0)
    return cfg, pca, PlannerModule(cfg, pca, stage=2)


def test_batch_gets_the_raster_target_and_the_camera_encoder_reads_frames() -> None:
    from drift.config import load_config
    from drift.train.run import batch_inputs

    cfg = load_config("smoke", [ON])
    assert batch_inputs(cfg, set()) == {"frames": None}
    assert batch_inputs(cfg, {"bev_semantic", "trajectory"}) == {"frames": None, "bev": BevSpec()}
    cfg = load_config("smoke", [ON, "losses.bev_semantic.height=32"])
    assert batch_inputs(cfg, {"bev_semantic"})["bev"].height == 32
    # with the bev encoder the raster is its input: the specs must agree (one file per cache)
    cfg = load_config("smoke", [ON, "model.encoder.name=bev"])
    assert batch_inputs(cfg, {"bev_semantic"}) == {"bev": BevSpec()}
    cfg = load_config("smoke", [ON, "model.encoder.name=bev", "losses.bev_semantic.height=32"])
    with pytest.raises(DriftError, match="losses.bev_semantic: its bev target .* differs"):
        batch_inputs(cfg, {"bev_semantic"})


def test_loss_decreases_on_a_fixed_batch_and_trains_the_encoder(tiny_cache: SceneCache) -> None:
    from drift.train.data import SceneDataset, collate
    from drift.train.run import batch_inputs

    cfg, pca, module = _module([ON])
    assert module.weights["bev_semantic"] == 1.0
    head = module.losses["bev_semantic"]
    assert module.loss_heads["bev_semantic"] is head
    dataset = SceneDataset(
        tiny_cache.root, pca, progress=False, inputs=batch_inputs(cfg, {"bev_semantic"})
    )
    batch = collate([dataset[i] for i in range(4)])
    assert batch["frames"].shape[:2] == (4, 4) and batch["bev"].shape == (4, 10, 64, 64)
    module.total_steps = 10
    optimizer = module.configure_optimizers()["optimizer"]
    optimized = {id(p) for group in optimizer.param_groups for p in group["params"]}
    assert head.queries.requires_grad and {id(p) for p in head.parameters()} <= optimized
    assert not {id(p) for p in head.parameters()} & {id(p) for p in module.model.parameters()}
    alpha = torch.full((4, 3), 0.5)
    values = []
    for step in range(15):
        optimizer.zero_grad()
        loss, logged = head(module.model(batch, alpha), batch)
        assert torch.isfinite(loss) and set(logged) == {"loss", "iou"}
        loss.backward()
        if step == 0:
            grads = [p.grad for p in module.model.encoder.parameters() if p.grad is not None]
            assert grads and sum(float(g.abs().sum()) for g in grads) > 0  # the encoder learns
        optimizer.step()
        values.append(float(loss.detach()))
    assert values[-1] < 0.7 * values[0], values


def test_bad_channels_and_weights_are_one_line() -> None:
    from drift.errors import ConfigError

    for override, message in [
        ("losses.bev_semantic.channels=[road,sky]", "channels=.*name each of road"),
        ("losses.bev_semantic.pos_weight=[2.0]", "pos_weight has 1 values for 6 channels"),
        ("losses.bev_semantic.grid_rows=128", "finer than the raster"),
    ]:
        with pytest.raises(ConfigError, match=message):
            _module([ON, override])


def test_default_hashes_unchanged_and_an_unweighted_section_is_not_hashed(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The profiles' hashes of commit 5a96dc9 (tests/test_bev.py) with the loss registered; its
    section counts only once a stage weighs it, and a stage-2 weight leaves stage 1's key."""
    import drift.experiments.runs as runs
    from drift.config import load_config
    from drift.experiments.runs import config_hash, stage1_key

    assert {p: config_hash(load_config(p)) for p in GOLDEN_HASHES} == GOLDEN_HASHES
    retuned = ["losses.bev_semantic.grid_rows=8", "losses.bev_semantic.channels=[road]"]
    assert config_hash(load_config("cpu", retuned)) == GOLDEN_HASHES["cpu"]
    weighted = config_hash(load_config("cpu", [ON]))
    assert weighted != GOLDEN_HASHES["cpu"]
    assert config_hash(load_config("cpu", [ON, *retuned])) != weighted
    monkeypatch.setattr(runs, "data_key", lambda train: "x")  # no cache: stage 1's data key
    assert stage1_key(load_config("cpu", [ON]), "-") == stage1_key(load_config("cpu"), "-")
    stage1_weighted = load_config("cpu", ["losses.stage1_weights.bev_semantic=1.0"])
    assert stage1_key(stage1_weighted, "-") != stage1_key(load_config("cpu"), "-")


def test_drift_train_with_bev_semantic_then_predict(
    drt_cache: SceneCache, tiny_cache: SceneCache, tmp_path: Path
) -> None:
    from drift.model.checkpoint import load_planner
    from drift.train.data import SceneDataset, collate

    run = tmp_path / "run"
    train = in_process(
        "drift.cli.train", "--profile", "smoke", "--scenes", str(drt_cache.root), "--out",
        str(run), "--no-progress",
        *[f"--set={o}" for o in [*TINY_TRAIN, "train.limit_train_batches=1",
                                  "train.stage1_epochs=1", "train.stage2_epochs=1", ON]],
    )  # fmt: skip
    assert train.returncode == 0, train.stderr[-3000:]
    weights = torch.load(run / "checkpoints" / "model.pt", weights_only=True)
    assert not [k for k in weights if "bev_semantic" in k or "loss_heads" in k]
    # the head is in the stage-2 Lightning checkpoint (exact resume), with its optimizer state
    last = torch.load(run / "checkpoints" / "stage2" / "last.ckpt", weights_only=True)
    head_keys = [k for k in last["state_dict"] if k.startswith("loss_heads.bev_semantic.")]
    assert "loss_heads.bev_semantic.queries" in head_keys
    _, pca, module = _module([ON])
    module.load_state_dict(last["state_dict"])  # strict: planner and head
    with open(run / "metrics.csv") as handle:
        rows = list(csv.DictReader(handle))
    columns = ("train/bev_semantic_epoch", "train/bev_semantic/iou_epoch")
    logged = [float(r[c]) for r in rows for c in columns if r.get(c)]
    assert len(logged) == 2 and all(np.isfinite(logged)), rows[0].keys()  # stage 2, one epoch
    cfg, planner, pca = load_planner(run)
    dataset = SceneDataset(tiny_cache.root, pca, progress=False, inputs=planner.inputs(cfg.model))
    batch = collate([dataset[i] for i in range(3)])
    assert "bev" not in batch  # prediction reads the camera only
    with torch.no_grad():
        poses = planner.propose(batch)["trajectory"]
    assert poses.shape == (3, 8, 3) and torch.isfinite(poses).all()
