"""`ego_mlp`: NAVSIM's EgoStatusMLP baseline (navsim.md §5.1), an MLP on (vx, vy, ax, ay, one-hot
command).

No sensors and no proposals. Sizes follow NAVSIM's ``ego_status_mlp_agent`` (hidden width 512,
3 hidden layers, ReLU); it is trained by the same pipeline as DRIFT (one stage, the trajectory
loss alone: ``loss_weights``).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from drift.data.scene import NUM_TRAJECTORY_POSES
from drift.registry import PLANNERS

HIDDEN = 512  # NAVSIM ego_status_mlp_agent: hidden_layer_dim 512


@PLANNERS.register("ego_mlp")
class EgoStatusMLP(nn.Module):
    """command (B, 4), ego (B, 4) → {"trajectory": (B, 8, 3)}."""

    proposes = False  # no proposal set: one stage, no α, no noise
    loss_weights = {"trajectory": 1.0}  # navsim.md §5.1: the ego MLP's only loss is on its poses
    noise_dim = None

    def __init__(self, hidden: int = HIDDEN, poses: int = NUM_TRAJECTORY_POSES) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(8, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden), nn.ReLU(),
            nn.Linear(hidden, poses * 3),
        )  # fmt: skip
        self.poses = poses

    @classmethod
    def from_config(cls, model_cfg: Any, pca: nn.Module, anchors: Any = None) -> EgoStatusMLP:
        return cls()

    @classmethod
    def inputs(cls, model_cfg: Any) -> dict[str, Any]:
        return {}  # no sensors: the dataset makes no frames or rasters (drift/train/data.py)

    def proposal_alpha(self, batch_size: int) -> None:
        return None  # no proposal set

    def propose(self, batch: dict, alpha: Any = None, noise: Any = None) -> dict:
        return self(batch)

    def forward(self, batch: dict, alpha: torch.Tensor | None = None, noise=None) -> dict:  # noqa: ANN001
        features = torch.cat([batch["ego"].float(), batch["command"].float()], dim=-1)
        trajectory = self.net(features).reshape(-1, self.poses, 3)
        return {"h": None, "x": None, "p": None, "alpha": alpha, "trajectory": trajectory}
