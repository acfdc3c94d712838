"""`learned`: the Scene-Aware Aggregation Head (paper §III-D).

1. For each α group a learnable query token cross-attends to that group's hidden proposal
   features h and pools them into one token.
2. The pooled tokens + navigation token + ego token form the query sequence; AggBlocks apply
   gated cross-attention to the scene tokens (a sigmoid gate on the attention output) and an
   MLP-Mixer over the sequence.
3. An MLP compresses the final sequence into one query vector, plus a residual from the mean of
   the input query sequence; LayerNorm + MLP head → T × (x, y, θ) with θ = π·tanh(z).

It consumes h only, never the decoded positions (paper §III-D). Groups: a proposal belongs to
the group of the nearest configured α (exact at inference, where α takes only those values; in
training α ~ U[0, 1] so the nearest-α rule buckets the continuous draws — the paper does not say
how its per-α pooling sees continuous α; this is our choice, documented).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from drift.data.scene import NUM_TRAJECTORY_POSES
from drift.model.blocks import CrossAttention, MixerBlock, mlp
from drift.ranges import COUNT, NONNEG_COUNT, POSITIVE
from drift.registry import AGGREGATORS


class GatedCrossAttention(nn.Module):
    """q + sigmoid(W q) ⊙ CrossAttn(q, scene) (paper §III-D: a sigmoid gate on the output)."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.cross = CrossAttention(dim, heads)
        self.gate = nn.Linear(dim, dim)

    def forward(self, queries: torch.Tensor, scene_tokens: torch.Tensor) -> torch.Tensor:
        return queries + torch.sigmoid(self.gate(queries)) * self.cross(queries, scene_tokens)


class AggBlock(nn.Module):
    def __init__(self, tokens: int, dim: int, heads: int) -> None:
        super().__init__()
        self.cross = GatedCrossAttention(dim, heads)
        self.mixer = MixerBlock(tokens, dim, adaptive=False)

    def forward(self, queries: torch.Tensor, scene_tokens: torch.Tensor) -> torch.Tensor:
        return self.mixer(self.cross(queries, scene_tokens))


@AGGREGATORS.register("learned")
class LearnedAggregator(nn.Module):
    """(h (B, K, D), α (B, K), scene tokens (B, S, D), nav (B, D), ego (B, D)) → (B, 8, 3)."""

    needs_proposals = False  # it reads h only (paper §III-D)
    # checked when the config is built (drift/ranges.py)
    ARG_RANGES = {
        "blocks": NONNEG_COUNT,
        "heads": COUNT,
        "poses": COUNT,
        "position_scale": POSITIVE,
    }

    def __init__(
        self,
        dim: int,
        group_alphas: tuple[float, ...] = (0.5, 0.9),
        blocks: int = 2,
        heads: int = 4,
        poses: int = NUM_TRAJECTORY_POSES,
        position_scale: float = 10.0,
    ) -> None:
        super().__init__()
        # the head emits O(1) numbers; × position_scale gives metres (waypoints reach ~40 m at
        # 4 s): a fixed output scale, so the last layer need not learn large weights
        self.position_scale = position_scale
        self.register_buffer("group_alphas", torch.tensor(list(group_alphas), dtype=torch.float32))
        groups = len(group_alphas)
        self.queries = nn.Parameter(torch.randn(groups, dim) * 0.02)  # one per α (§III-D)
        self.pool = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.pool_norm = nn.LayerNorm(dim)
        tokens = groups + 2  # pooled proposals + navigation + ego state
        self.blocks = nn.ModuleList(AggBlock(tokens, dim, heads) for _ in range(blocks))
        self.compress = mlp(tokens * dim, dim, dim)
        self.head_norm = nn.LayerNorm(dim)
        self.head = mlp(dim, dim, poses * 3)
        self.poses = poses

    @classmethod
    def tiny_kwargs(cls) -> dict:
        return {"blocks": 1, "heads": 2}

    def group_of(self, alpha: torch.Tensor) -> torch.Tensor:
        """(B, K) → (B, K) index of the nearest configured α."""
        return (alpha[..., None] - self.group_alphas).abs().argmin(-1)

    def pooled(self, h: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
        """(B, G, D): each group's query attends over that group's proposals only."""
        batch = h.shape[0]
        groups = self.group_alphas.shape[0]
        member = self.group_of(alpha)[:, None, :] == torch.arange(groups, device=h.device)[:, None]
        # a group without members in this batch (possible only for random training α) attends
        # over all proposals rather than over nothing
        member = member | ~member.any(-1, keepdim=True)
        queries = self.queries.expand(batch, -1, -1)
        keys = self.pool_norm(h)
        out, _ = self.pool(queries, keys, keys, attn_mask=~member.repeat_interleave(
            self.pool.num_heads, dim=0
        ), need_weights=False)  # fmt: skip
        return out

    def forward(
        self,
        h: torch.Tensor,
        alpha: torch.Tensor,
        scene_tokens: torch.Tensor,
        nav: torch.Tensor,
        ego: torch.Tensor,
        proposals: torch.Tensor | None = None,
    ) -> torch.Tensor:
        queries = torch.cat([self.pooled(h, alpha), nav[:, None], ego[:, None]], dim=1)
        mean_query = queries.mean(dim=1)
        tokens = queries
        for block in self.blocks:
            tokens = block(tokens, scene_tokens)
        vector = self.compress(tokens.flatten(1)) + mean_query  # residual from the mean query
        raw = self.head(self.head_norm(vector)).reshape(-1, self.poses, 3)
        heading = math.pi * torch.tanh(raw[..., 2:])  # paper §III-D: θ = π·tanh(z)
        return torch.cat([raw[..., :2] * self.position_scale, heading], dim=-1)
