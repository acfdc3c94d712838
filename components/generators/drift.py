"""`drift`: the DRIFT decoder (paper §III-B, Eq. proposal_path).

Per proposal k: a Gaussian noise vector becomes the trajectory token; with the navigation-command
token and the ego-state token it forms a 3-token sequence. Each Decoder Block lets the trajectory
token cross-attend to the scene tokens (residual), then runs an MLP-Mixer over the 3 tokens with
the proposal's drift intensity α injected by adaLN. The final trajectory token is the hidden
proposal feature h_k; f_ψ maps it to PCA coefficients x_k and the fixed inverse PCA decodes the
positions p_k = μ + U x_k. Any mix of α values and counts goes through in one batched pass.
"""

from __future__ import annotations

import torch
from torch import nn

from drift.model.blocks import AlphaEmbedding, CrossAttention, MixerBlock, mlp
from drift.ranges import COUNT, NONNEG_COUNT
from drift.registry import GENERATORS

DECODER_TOKENS = 3  # paper §III-B: trajectory, navigation command, ego state


class DecoderBlock(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.cross = CrossAttention(dim, heads)
        self.mixer = MixerBlock(DECODER_TOKENS, dim, adaptive=True)

    def forward(
        self, tokens: torch.Tensor, scene_tokens: torch.Tensor, alpha_emb: torch.Tensor
    ) -> torch.Tensor:
        """tokens (B, K, 3, D), scene tokens (B, S, D), α embedding (B, K, D)."""
        batch, k, _, dim = tokens.shape
        trajectory = tokens[:, :, 0] + self.cross(tokens[:, :, 0], scene_tokens)  # residual
        tokens = torch.cat([trajectory[:, :, None], tokens[:, :, 1:]], dim=2)
        mixed = self.mixer(tokens.reshape(batch * k, DECODER_TOKENS, dim), alpha_emb.flatten(0, 1))
        return mixed.reshape(batch, k, DECODER_TOKENS, dim)


@GENERATORS.register("drift")
class DriftGenerator(nn.Module):
    """(scene tokens (B, S, D), nav (B, D), ego (B, D), α (B, K)) → h (B, K, D), x (B, K, d),
    p (B, K, 8, 2). ``pca`` is the fixed decoder module (drift.model.pca.TrajectoryPCA)."""

    proposal_loss = "drift"  # the loss that trains the proposals (drift/train/module.py)
    decodes_proposals = True  # p: the PCA-decoded positions
    count_arg = None  # any number of proposals in one pass
    # checked when the config is built (drift/ranges.py)
    ARG_RANGES = {"blocks": NONNEG_COUNT, "heads": COUNT, "noise_dim": COUNT}

    def __init__(
        self,
        dim: int,
        pca: nn.Module,
        latent_dim: int = 8,
        blocks: int = 4,
        heads: int = 4,
        noise_dim: int | None = None,
    ) -> None:
        super().__init__()
        self.noise_dim = noise_dim or dim  # the noise vector is the trajectory token (§III-B)
        self.noise_in = nn.Linear(self.noise_dim, dim)
        self.alpha = AlphaEmbedding(dim)
        self.blocks = nn.ModuleList(DecoderBlock(dim, heads) for _ in range(blocks))
        self.norm = nn.LayerNorm(dim)
        self.f_psi = mlp(dim, dim, latent_dim)  # paper §III-B: h_k → PCA coefficients x_k
        self.pca = pca

    @classmethod
    def tiny_kwargs(cls) -> dict:
        return {"blocks": 1, "heads": 2}

    def forward(
        self,
        scene_tokens: torch.Tensor,
        nav: torch.Tensor,
        ego: torch.Tensor,
        alpha: torch.Tensor,
        noise: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        batch, k = alpha.shape
        if noise is None:
            noise = torch.randn(batch, k, self.noise_dim, device=alpha.device)
        trajectory = self.noise_in(noise)
        tokens = torch.stack(
            [trajectory, nav[:, None].expand(-1, k, -1), ego[:, None].expand(-1, k, -1)], dim=2
        )
        alpha_emb = self.alpha(alpha)
        for block in self.blocks:
            tokens = block(tokens, scene_tokens, alpha_emb)
        h = self.norm(tokens[:, :, 0])
        x = self.f_psi(h) * self.pca.std  # unit-variance output × the PCA's per-coefficient std
        return {"h": h, "x": x, "p": self.pca(x), "alpha": alpha}
