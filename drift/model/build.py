"""build_model: a config's planner, made by the ``PLANNERS`` registry (ARCHITECTURE.md "Layout").

Here, not in drift/train, so that loading a planner for inference (drift/model/checkpoint.py,
drift-predict) never imports Lightning. What a planner can do is read from its class
(``inputs``, ``proposes``, ``loss_weights``: drift/registry.py, ``Planner``), never from
its name.
"""

from __future__ import annotations

from typing import Any

import torch
from omegaconf import DictConfig

from drift.model.pca import TrajectoryPCA
from drift.registry import PLANNERS


def planner_class(cfg: DictConfig) -> Any:
    """The registered planner class of ``model.planner`` (its capability attributes)."""
    return PLANNERS.get(str(cfg.model.planner))


def build_model(cfg: DictConfig, pca: TrajectoryPCA, anchors: Any = None) -> torch.nn.Module:
    """The planner; ``anchors`` (K, 8, 2): a run's fitted generator anchors (anchors.npz) or None."""
    return planner_class(cfg).from_config(cfg.model, pca.torch_decoder(), anchors)
