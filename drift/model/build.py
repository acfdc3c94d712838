"""build_model: a config's planner, assembled from registry names (ARCHITECTURE.md "Layout").

Here, not in drift/train, so that loading a planner for inference (drift/model/checkpoint.py,
drift-predict) never imports Lightning.
"""

from __future__ import annotations

from typing import Any

import torch
from omegaconf import DictConfig

from drift.model.pca import TrajectoryPCA


def build_model(cfg: DictConfig, pca: TrajectoryPCA, anchors: Any = None) -> torch.nn.Module:
    """The planner; ``anchors`` (K, 8, 2): a run's fitted generator anchors (anchors.npz) or None."""
    if cfg.model.planner == "ego_mlp":
        from drift.model.ego_mlp import EgoStatusMLP

        return EgoStatusMLP()
    from drift.model.planner import DriftPlanner

    return DriftPlanner(cfg.model, pca.torch_decoder(), anchors=anchors)
