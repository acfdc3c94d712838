"""NAVSIM's EgoStatusMLP baseline (navsim.md §5.1): an MLP on (vx, vy, ax, ay, one-hot command).

No sensors. Sizes follow NAVSIM's ``ego_status_mlp_agent`` (hidden width 512, 3 hidden layers,
ReLU); it is trained by the same pipeline as DRIFT (one stage, the trajectory loss).
"""

from __future__ import annotations

import torch
from torch import nn

from drift.data.scene import NUM_TRAJECTORY_POSES

HIDDEN = 512  # NAVSIM ego_status_mlp_agent: hidden_layer_dim 512


class EgoStatusMLP(nn.Module):
    """command (B, 4), ego (B, 4) → {"trajectory": (B, 8, 3)}."""

    def __init__(self, hidden: int = HIDDEN, poses: int = NUM_TRAJECTORY_POSES) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(8, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden), nn.ReLU(),
            nn.Linear(hidden, poses * 3),
        )  # fmt: skip
        self.poses = poses

    def forward(self, batch: dict, alpha: torch.Tensor | None = None, noise=None) -> dict:  # noqa: ANN001
        features = torch.cat([batch["ego"].float(), batch["command"].float()], dim=-1)
        trajectory = self.net(features).reshape(-1, self.poses, 3)
        return {"h": None, "x": None, "p": None, "alpha": alpha, "trajectory": trajectory}
