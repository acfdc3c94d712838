"""`mean`: the mean of the decoded proposals (paper Table IV, "w/o Aggregation Head").

Used at inference on the full model's checkpoint: the final positions are the mean of the K
decoded proposal positions p; headings follow the path (direction of travel between consecutive
waypoints, the first from the origin), since the PCA branch predicts positions only.
"""

from __future__ import annotations

import torch
from torch import nn

from drift.registry import AGGREGATORS

STANDSTILL_M = 0.05  # below this step length the heading is carried over (no direction)


def path_headings(positions: torch.Tensor) -> torch.Tensor:
    """(B, T, 2) → (B, T) heading of each waypoint from the step that reaches it."""
    previous = torch.cat([torch.zeros_like(positions[:, :1]), positions[:, :-1]], dim=1)
    step = positions - previous
    heading = torch.atan2(step[..., 1], step[..., 0])
    moving = step.norm(dim=-1) > STANDSTILL_M
    out = []
    last = torch.zeros_like(heading[:, 0])
    for t in range(positions.shape[1]):
        last = torch.where(moving[:, t], heading[:, t], last)
        out.append(last)
    return torch.stack(out, dim=1)


@AGGREGATORS.register("mean")
class MeanAggregator(nn.Module):
    """(h, α, scene tokens, nav, ego, proposals p (B, K, 8, 2)) → (B, 8, 3); no parameters."""

    needs_proposals = True  # the mean of the decoded positions p

    def __init__(self, dim: int = 0, group_alphas: tuple[float, ...] = ()) -> None:
        super().__init__()

    @classmethod
    def tiny_kwargs(cls) -> dict:
        return {}

    def forward(
        self,
        h: torch.Tensor,
        alpha: torch.Tensor,
        scene_tokens: torch.Tensor,
        nav: torch.Tensor,
        ego: torch.Tensor,
        proposals: torch.Tensor | None = None,
    ) -> torch.Tensor:
        if proposals is None:
            raise ValueError("aggregator 'mean' needs decoded proposals: use generator 'drift'")
        positions = proposals.mean(dim=1)
        return torch.cat([positions, path_headings(positions)[..., None]], dim=-1)
