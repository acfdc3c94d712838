"""`none`: no proposal generator (paper Table IV, "w/o DRIFT decoder").

The aggregator receives learned query tokens in place of proposal features (one learned token,
shifted by the embedding of the slot's α so the per-α pooling still sees its groups); there are
no PCA coefficients and no decoded proposals, so the drift loss is skipped.
"""

from __future__ import annotations

import torch
from torch import nn

from drift.model.blocks import AlphaEmbedding
from drift.registry import GENERATORS


@GENERATORS.register("none")
class NoGenerator(nn.Module):
    """(scene tokens, nav, ego, α (B, K)) → h (B, K, D) learned tokens; x and p are None."""

    proposal_loss = None  # no proposals, so no proposal loss (paper Table IV)
    decodes_proposals = False  # x and p are None
    count_arg = None  # K only sizes the learned query tokens

    def __init__(self, dim: int, pca: nn.Module | None = None, latent_dim: int = 8) -> None:
        super().__init__()
        self.query = nn.Parameter(torch.randn(dim) * 0.02)
        self.alpha = AlphaEmbedding(dim)

    @classmethod
    def tiny_kwargs(cls) -> dict:
        return {}

    def forward(
        self,
        scene_tokens: torch.Tensor,
        nav: torch.Tensor,
        ego: torch.Tensor,
        alpha: torch.Tensor,
        noise: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor | None]:
        h = self.query + self.alpha(alpha)
        return {"h": h, "x": None, "p": None, "alpha": alpha}
