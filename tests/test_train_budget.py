"""Equal encoder budgets (issue 12 F): stage 1 freezes the encoder backbone by default, so Full
DRIFT's encoder trains for the stage-2 epochs only, like every row without a stage 1."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from drift.config import load_config
from drift.errors import ConfigError
from drift.model.pca import TrajectoryPCA
from drift.train.module import PlannerModule
from drift.train.run import stages


def _pca() -> TrajectoryPCA:
    rng = np.random.default_rng(0)
    t = np.linspace(0.5, 4.0, 8)
    speeds = rng.uniform(0, 15, (64, 1))
    curves = rng.normal(0, 0.05, (64, 1))
    positions = np.stack([speeds * t, curves * (speeds * t) ** 2], axis=-1)
    return TrajectoryPCA.fit(positions)


def _backbone_trainable(module: PlannerModule) -> set[bool]:
    backbone = getattr(module.model.encoder, "backbone", module.model.encoder)
    return {p.requires_grad for p in backbone.parameters()}


@pytest.mark.parametrize(
    "mode, trainable_in_stage1", [("frozen", False), ("frozen_if_pretrained", True),
                                  ("trainable", True)]
)  # fmt: skip
def test_stage1_encoder_switch(mode: str, trainable_in_stage1: bool) -> None:
    cfg = load_config("smoke", [f"train.stage1_encoder={mode}"])
    torch.manual_seed(0)
    stage1 = PlannerModule(cfg, _pca(), stage=1)
    assert _backbone_trainable(stage1) == {trainable_in_stage1}
    assert _backbone_trainable(PlannerModule(cfg, _pca(), stage=2)) == {True}
    # the projection to the planner width learns in stage 1 whatever the mode (Drive-JEPA)
    assert all(p.requires_grad for p in stage1.model.encoder.project.parameters())


def test_default_budget_is_equal_across_component_rows() -> None:
    """The encoder backbone of every component-table row trains for stage2_epochs exactly."""
    for train in ([], ["losses.road.enabled=false"], ["model.generator.name=none"]):
        cfg = load_config("cpu", train)
        encoder_epochs = sum(
            epochs
            for stage, epochs in stages(cfg)
            if stage == 2 or cfg.train.stage1_encoder != "frozen"
        )
        assert encoder_epochs == cfg.train.stage2_epochs


def test_bad_stage1_encoder_is_one_line() -> None:
    with pytest.raises(ConfigError, match="train.stage1_encoder='thawed'; valid: frozen"):
        load_config("smoke", ["train.stage1_encoder=thawed"])


def test_latency_cells_load_weights_strictly(tiny_run, drt_cache, tmp_path) -> None:
    """A grid latency cell times the trained model or refuses (issue 12 G: was strict=False)."""
    import shutil

    from drift.errors import DriftError
    from drift.experiments.bench.grid_latency import model_latency

    result = model_latency(tiny_run, drt_cache.root, iterations=2)
    assert result["proposals"] == 48 and result["module"]["calls"] == 2
    damaged = tmp_path / "run"
    shutil.copytree(tiny_run, damaged)
    weights = damaged / "checkpoints" / "model.pt"
    state = torch.load(weights, weights_only=True)
    state.pop(next(k for k in state if k.startswith("generator.")))
    torch.save(state, weights)
    with pytest.raises(DriftError, match="the weights do not match the model its config builds"):
        model_latency(damaged, drt_cache.root, iterations=2)
