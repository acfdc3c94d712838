"""Building blocks shared by the generators and aggregators (paper §III-B, §III-D).

Shapes: tokens (N, L, D); conditioning vectors (N, D).
"""

from __future__ import annotations

import math

import torch
from torch import nn

ALPHA_FREQUENCIES = 256  # methods.md §0.6: the official α embedding, 256 sinusoidal dims
ALPHA_MAX_PERIOD = 10000.0  # methods.md §1.6
# α ∈ [0, 1] is spread like a diffusion timestep in [0, 1000] before the sinusoid, so the
# embedding resolves 0.5 from 0.9 (with max period 10000, raw α would barely turn the phases)
ALPHA_SCALE = 1000.0


def sinusoidal_embedding(values: torch.Tensor, dim: int = ALPHA_FREQUENCIES) -> torch.Tensor:
    """(...,) → (..., dim) sin/cos features of values·ALPHA_SCALE."""
    half = dim // 2
    frequencies = torch.exp(
        -math.log(ALPHA_MAX_PERIOD)
        * torch.arange(half, dtype=torch.float32, device=values.device)
        / half
    )
    angles = values.float()[..., None] * ALPHA_SCALE * frequencies
    return torch.cat([torch.cos(angles), torch.sin(angles)], dim=-1)


class AlphaEmbedding(nn.Module):
    """methods.md §0.6: sinusoid → Linear–SiLU–Linear (the drift intensity α's embedding)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(ALPHA_FREQUENCIES, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, alpha: torch.Tensor) -> torch.Tensor:
        """(...,) → (..., D)."""
        return self.mlp(sinusoidal_embedding(alpha))


class AdaLN(nn.Module):
    """paper Eq. adaln: γ(α) ⊙ LayerNorm(x) + β(α); γ starts at 1 and β at 0."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False)
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 2 * dim))
        nn.init.zeros_(self.modulation[-1].weight)
        nn.init.zeros_(self.modulation[-1].bias)

    def forward(self, tokens: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        gamma, beta = self.modulation(condition)[:, None, :].chunk(2, dim=-1)
        return (1 + gamma) * self.norm(tokens) + beta


class MixerBlock(nn.Module):
    """MLP-Mixer over L tokens: token mixing then channel mixing, each pre-normed and residual.

    With ``adaptive`` the norms are adaLN on a conditioning vector (the DRIFT decoder, paper
    §III-B); otherwise plain LayerNorm (the AggBlocks, paper §III-D).
    """

    def __init__(self, tokens: int, dim: int, adaptive: bool, expansion: int = 4) -> None:
        super().__init__()
        self.adaptive = adaptive
        self.norm_tokens = AdaLN(dim) if adaptive else nn.LayerNorm(dim)
        self.norm_channels = AdaLN(dim) if adaptive else nn.LayerNorm(dim)
        hidden_tokens = max(4 * tokens, 8)
        self.token_mlp = nn.Sequential(
            nn.Linear(tokens, hidden_tokens), nn.GELU(), nn.Linear(hidden_tokens, tokens)
        )
        self.channel_mlp = nn.Sequential(
            nn.Linear(dim, expansion * dim), nn.GELU(), nn.Linear(expansion * dim, dim)
        )

    def _norm(self, norm: nn.Module, x: torch.Tensor, condition: torch.Tensor | None):
        return norm(x, condition) if self.adaptive else norm(x)

    def forward(self, tokens: torch.Tensor, condition: torch.Tensor | None = None) -> torch.Tensor:
        mixed = self.token_mlp(self._norm(self.norm_tokens, tokens, condition).transpose(1, 2))
        tokens = tokens + mixed.transpose(1, 2)
        return tokens + self.channel_mlp(self._norm(self.norm_channels, tokens, condition))


class CrossAttention(nn.Module):
    """Queries (B, Q, D) attend to scene tokens (B, S, D); pre-norm on both; returns (B, Q, D).

    Each query is independent of the others, so K proposals of a scene share one key / value
    projection of that scene's tokens (no copy per proposal).
    """

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.norm_query = nn.LayerNorm(dim)
        self.norm_scene = nn.LayerNorm(dim)
        self.attention = nn.MultiheadAttention(dim, heads, batch_first=True)

    def forward(self, queries: torch.Tensor, scene_tokens: torch.Tensor) -> torch.Tensor:
        scene = self.norm_scene(scene_tokens)
        out, _ = self.attention(self.norm_query(queries), scene, scene, need_weights=False)
        return out


def mlp(in_dim: int, hidden: int, out_dim: int, layers: int = 2) -> nn.Sequential:
    """Linear–GELU stack with ``layers`` linear layers."""
    modules: list[nn.Module] = []
    width = in_dim
    for _ in range(layers - 1):
        modules += [nn.Linear(width, hidden), nn.GELU()]
        width = hidden
    modules.append(nn.Linear(width, out_dim))
    return nn.Sequential(*modules)


def conv_stack(in_channels: int, widths: tuple[int, ...]) -> nn.Sequential:
    """Strided 3×3 conv → GroupNorm → GELU blocks, one per width; each halves the resolution
    (the CPU encoders' backbone: components/encoders/cnn.py, bev.py)."""
    layers: list[nn.Module] = []
    previous = in_channels
    for width in widths:
        layers += [
            nn.Conv2d(previous, width, 3, stride=2, padding=1),
            nn.GroupNorm(min(8, width), width),
            nn.GELU(),
        ]
        previous = width
    return nn.Sequential(*layers)


def cell_tokens(
    features: torch.Tensor, project: nn.Module, cell_embedding: torch.Tensor
) -> torch.Tensor:
    """Feature map (N, C, h, w) → one token per cell (N, h·w, D): projected, plus the learned
    embedding of its cell (max_cells, D); a map with more cells than embeddings is refused."""
    cells = features.shape[-2] * features.shape[-1]
    if cells > cell_embedding.shape[0]:
        raise ValueError(
            f"{cells} feature cells per frame exceed max_cells={cell_embedding.shape[0]}; "
            "raise it or add a conv block"
        )
    return project(features.flatten(2).transpose(1, 2)) + cell_embedding[:cells]
