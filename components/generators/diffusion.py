"""`diffusion`: a DiffusionDrive-style truncated-diffusion proposal generator (methods.md §2).

The paper's diffusion baseline: DiffusionDrive's truncated-diffusion head replaces the DRIFT
decoder on the same scene, navigation and ego tokens, and all K denoised modes go to the same
Aggregation Head (methods.md §2.6), so the two planners differ only in the proposal generator.

- **Anchors** (methods.md §2.1): K K-means centres of the train split's expert positions
  (K, 8, 2), metres, local frame; drift-train fits them next to the PCA (``anchors.npz`` in the
  run directory, drift/train/run.py) and the planner passes them as the fixed argument
  ``anchors``. They are a buffer, so the state dict holds them too. K = ``anchors_count``: 48 by
  default (DRIFT's proposal count, a like-for-like comparison); 20 reproduces DiffusionDrive.
  Without fitted anchors (unit tests; a model about to load a state dict, which holds them) the
  anchors are K seeded Gaussian draws from the PCA (coefficients ~ N(0, σ²), decoded).
- **Normalization** (methods.md §2.1): x' = 2(x + 1.2)/56.9 − 1, y' = 2(y + 20)/46 − 1; noise is
  added in this [−1, 1] box, the decoder sees and predicts metres.
- **Schedule** (methods.md §2.2): diffusers' DDIMScheduler(1000 steps, "scaled_linear",
  prediction_type="sample") written out in torch: β_t = (√β₀ + t/999 (√β₁ − √β₀))², β₀ = 1e-4,
  β₁ = 0.02, ᾱ_t = Π(1 − β); x₀-prediction; clip_sample on; final ᾱ = 1; η = 0.
- **Training** (methods.md §2.2): one t ~ U{0, …, 49} per scene; the K normalized anchors are
  noised, x_t = √ᾱ_t a + √(1 − ᾱ_t) ε, clamped to [−1, 1], denormalized and decoded at once.
- **Inference** (not ``self.training``; methods.md §2.2, DiffusionDrive's ``forward_test``):
    1. x = √ᾱ₈ a + √(1 − ᾱ₈) ε (the anchors noised at t_trunc = 8; not clamped yet);
    2. decoder call 1 on the points denorm(clamp(x)) with timestep 10;
    3. the DDIM update from t = 10 to t = 9 (``set_timesteps(1000)``: the previous timestep is
       t − 1) with x₀ = clip(norm(call 1's last-layer regression)):
       ε̂ = (x − √ᾱ₁₀ x₀)/√(1 − ᾱ₁₀), x ← √ᾱ₉ x₀ + √(1 − ᾱ₉) ε̂;
    4. decoder call 2 on denorm(clamp(x)) with timestep 0;
    5. the proposals are call 2's last-layer regression, in metres, as DiffusionDrive returns
       its plan. The DDIM update after t = 0 (ᾱ_prev = 1) would only clip that regression to
       the normalization box and DiffusionDrive does not use it, so it is not computed.
  Two decoder calls, each through the ``layers``-layer cascade.
- **Decoder** (methods.md §2.3): per mode a query = MLP of the DAB-DETR sine embedding of its 8
  waypoints (64 dims each, on metres × 2π); the timestep's sinusoidal embedding → MLP (Mish).
  Each cascade layer (own weights): cross-attention to the scene tokens, residual, LayerNorm
  (in place of DiffusionDrive's BEV grid sampling and agent cross-attention: our scene tokens
  are neither a BEV grid nor agent queries); cross-attention to the nav and ego tokens, residual,
  LayerNorm; FFN then LayerNorm with no residual (as the code); timestep modulation
  f·(1 + scale) + shift; heads: a classification logit per mode (bias for prior 0.01) and an
  8 × 2 offset added to the layer's input points (no heading: the Aggregation Head predicts it).
  Layer k + 1 takes layer k's predicted points, detached. DiffusionDrive feeds every layer the
  same first-layer query and lets the new points act through the BEV sampling only; with no BEV
  grid, layer k + 1's query here is layer k's features plus the query embedding of its points.
- **Outputs**: "h" the last layer's mode features (B, K, D) for the Aggregation Head; "p" the
  denoised positions (B, K, 8, 2); "x" their PCA coefficients (B, K, d) (not trained on: the
  drift loss is not this generator's); "alpha" (B, K); "best" (B, 8, 2), the highest-scoring mode
  (DiffusionDrive's own plan); "diffusion" what components/losses/diffusion.py needs: "cls"
  (L, B, K) and "reg" (L, B, K, 8, 2) per cascade layer (of the last decoder call), "anchors"
  (K, 8, 2), plus the decoder call's input "points" (B, K, 8, 2) and "timesteps" (B,).
- **Noise**: ``noise`` (B, K, 16) is ε for the K anchors (``noise_dim = 16``: 8 waypoints × 2 in
  the normalized box), so drift-predict's per-scene seeds work; None draws it.

α: a diffusion head has no drift intensity. The generator always returns its K anchors' modes;
anchor i carries the α of slot i of the architecture's α groups (``model.alpha_groups``; the
planner passes that row as the fixed argument ``slot_alphas``) and returns it as
``out["alpha"]``, which the planner hands to the aggregator in place of its input α: the learned
head's per-α pooling then sees the same fixed groups of anchors in training and prediction. The
input α is otherwise unused: in training the module's α draws (32 α ~ U[0, 1]) are ignored; at
inference its count K must be the anchor count, else a ValueError (AnchorCountError, also a
one-line ConfigError) says to set ``model.inference.counts`` summing to it. The default sets
(32 + 16 = 48) match the default 48 anchors; the constructor checks ``model.alpha_groups``.

Over 400 lines: the anchors, the truncated noise schedule, the denoiser and its loss are one
method (methods.md §2) and must agree on shapes and schedules; split, each part would only make
sense beside the others.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from drift.errors import ConfigError
from drift.ranges import COUNT, FRACTION
from drift.registry import GENERATORS

NUM_POSES = 8  # methods.md §2.1: 4 s at 0.5 s
TRAIN_TIMESTEPS = 1000  # methods.md §2.2: DDIMScheduler(num_train_timesteps=1000)
BETA_START, BETA_END = 1e-4, 0.02  # methods.md §2.2: diffusers defaults (scaled_linear)
TRUNCATED_STEPS = 50  # methods.md §2.2: training t ~ U{0, …, 49}, the first 5 % of the schedule
INFERENCE_NOISE_STEP = 8  # methods.md §2.2: the anchors are noised at t_trunc = 8
INFERENCE_STEPS = (10, 0)  # methods.md §2.2: step ratio 20 / 2 = 10 → decoder calls at [10, 0]
# methods.md §2.1: x' = 2(x + 1.2)/56.9 − 1, y' = 2(y + 20)/46 − 1
NORM_OFFSET = (1.2, 20.0)
NORM_RANGE = (56.9, 46.0)
WAYPOINT_EMBED = 64  # methods.md §2.3: 32 sine dims for x and 32 for y per waypoint
SINE_TEMPERATURE = 10000.0  # methods.md §2.3: DAB-DETR's gen_sineembed_for_position
TIME_MAX_PERIOD = 10000.0  # methods.md §2.3: the sinusoidal timestep embedding (SinusoidalPosEmb)
CLS_PRIOR = 0.01  # methods.md §2.3: classification bias for prior probability 0.01
DROPOUT = 0.1  # methods.md §2.3
FFN_EXPANSION = 4  # methods.md §2.3: FFN 256 → 1024 → 256, time MLP 256 → 1024 → 256
DEFAULT_ANCHORS = 48  # methods.md §2.6: DRIFT's 48 proposals (20 reproduces DiffusionDrive)


class AnchorCountError(ConfigError, ValueError):
    """The inference proposal set does not have one slot per anchor (a one-line config error)."""


def alphas_cumprod(
    steps: int = TRAIN_TIMESTEPS, beta_start: float = BETA_START, beta_end: float = BETA_END
) -> torch.Tensor:
    """(steps,) ᾱ_t of diffusers' "scaled_linear" schedule (methods.md §2.2), float32 as there."""
    betas = torch.linspace(beta_start**0.5, beta_end**0.5, steps, dtype=torch.float32) ** 2
    return torch.cumprod(1.0 - betas, dim=0)


def add_noise(
    x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor, cumprod: torch.Tensor
) -> torch.Tensor:
    """q(x_t | x₀) = √ᾱ_t x₀ + √(1 − ᾱ_t) ε with one t per batch row (diffusers' add_noise)."""
    a = cumprod.to(x0.device)[t].to(x0.dtype).reshape(-1, *([1] * (x0.ndim - 1)))
    return a.sqrt() * x0 + (1.0 - a).sqrt() * noise


def ddim_step(
    x0: torch.Tensor, t: int, sample: torch.Tensor, cumprod: torch.Tensor
) -> torch.Tensor:
    """DDIMScheduler.step with η = 0, clip_sample, final ᾱ = 1 and ``set_timesteps(1000)``
    (previous timestep t − 1): x_{t−1} from the x₀-prediction ``x0`` and the sample x_t."""
    a_t = cumprod[t].to(sample)
    a_prev = cumprod[t - 1].to(sample) if t > 0 else sample.new_ones(())  # final ᾱ = 1
    x0 = x0.clamp(-1.0, 1.0)  # clip_sample (range 1)
    epsilon = (sample - a_t.sqrt() * x0) / (1.0 - a_t).sqrt()
    return a_prev.sqrt() * x0 + (1.0 - a_prev).sqrt() * epsilon


def _box(
    points: torch.Tensor, offset: torch.Tensor | None, extent: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """NORM_OFFSET and NORM_RANGE for ``points``: the given tensors (the generator's float32
    buffers, already on the device: no host-to-device copy per call) when they have the points'
    dtype and device, else new ones from the constants (the same values in every dtype)."""
    if offset is None or offset.dtype != points.dtype or offset.device != points.device:
        offset = points.new_tensor(NORM_OFFSET)
    if extent is None or extent.dtype != points.dtype or extent.device != points.device:
        extent = points.new_tensor(NORM_RANGE)
    return offset, extent


def normalize(
    points: torch.Tensor, offset: torch.Tensor | None = None, extent: torch.Tensor | None = None
) -> torch.Tensor:
    """(..., 2) metres → DiffusionDrive's [−1, 1] box (methods.md §2.1)."""
    offset, extent = _box(points, offset, extent)
    return 2.0 * (points + offset) / extent - 1.0


def denormalize(
    points: torch.Tensor, offset: torch.Tensor | None = None, extent: torch.Tensor | None = None
) -> torch.Tensor:
    """(..., 2) normalized → metres (the inverse of :func:`normalize`)."""
    offset, extent = _box(points, offset, extent)
    return (points + 1.0) / 2.0 * extent - offset


def waypoint_embedding(points: torch.Tensor) -> torch.Tensor:
    """(..., 8, 2) metres → (..., 8 · 64): DAB-DETR sine embedding of each waypoint's x and y
    (32 dims each: sin on even, cos on odd frequencies, of metres × 2π)."""
    half = WAYPOINT_EMBED // 2
    index = torch.arange(half, dtype=torch.float32, device=points.device)
    frequencies = SINE_TEMPERATURE ** (2 * torch.div(index, 2, rounding_mode="floor") / half)
    angles = (points.float() * 2 * math.pi)[..., None] / frequencies  # (..., 8, 2, 32)
    features = torch.stack([angles[..., 0::2].sin(), angles[..., 1::2].cos()], dim=-1)
    return features.flatten(-4)


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """(B,) integer timesteps → (B, dim) sin/cos features (diffusion policy's SinusoidalPosEmb)."""
    half = dim // 2
    scale = math.log(TIME_MAX_PERIOD) / max(half - 1, 1)
    frequencies = torch.exp(-scale * torch.arange(half, dtype=torch.float32, device=t.device))
    angles = t.float()[:, None] * frequencies
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


def pca_anchors(pca: nn.Module, count: int) -> torch.Tensor:
    """(count, 8, 2) seeded Gaussian draws of the PCA (coefficients ~ N(0, σ²)), decoded: the
    stand-in anchors when no fitted ones are given."""
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        coefficients = torch.randn(count, pca.std.shape[0], generator=generator) * pca.std
        return pca(coefficients).float()


def _cls_branch(dim: int) -> nn.Sequential:
    """(Linear–ReLU–LayerNorm) × 2 → Linear(D, 1), bias for prior probability 0.01."""
    head = nn.Sequential(
        nn.Linear(dim, dim), nn.ReLU(), nn.LayerNorm(dim),
        nn.Linear(dim, dim), nn.ReLU(), nn.LayerNorm(dim),
        nn.Linear(dim, 1),
    )  # fmt: skip
    nn.init.constant_(head[-1].bias, -math.log((1 - CLS_PRIOR) / CLS_PRIOR))
    return head


class DiffusionDecoderLayer(nn.Module):
    """One cascade layer (methods.md §2.3): mode features (B, K, D) at points (B, K, 8, 2) →
    (features, cls logits (B, K), regressed points (B, K, 8, 2) = points + offsets)."""

    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.scene_attention = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.condition_attention = nn.MultiheadAttention(
            dim, heads, dropout=dropout, batch_first=True
        )
        self.dropout_scene = nn.Dropout(dropout)
        self.dropout_condition = nn.Dropout(dropout)
        self.norm_scene = nn.LayerNorm(dim)
        self.norm_condition = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(
            nn.Linear(dim, FFN_EXPANSION * dim), nn.ReLU(), nn.Linear(FFN_EXPANSION * dim, dim)
        )
        self.norm_ffn = nn.LayerNorm(dim)
        self.modulation = nn.Sequential(nn.Mish(), nn.Linear(dim, 2 * dim))  # scale and shift
        self.cls = _cls_branch(dim)
        self.reg = nn.Sequential(
            nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, dim), nn.ReLU(),
            nn.Linear(dim, NUM_POSES * 2),
        )  # fmt: skip

    def forward(
        self,
        features: torch.Tensor,
        points: torch.Tensor,
        scene_tokens: torch.Tensor,
        conditions: torch.Tensor,
        time_embedding: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        attended, _ = self.scene_attention(features, scene_tokens, scene_tokens, need_weights=False)
        x = self.norm_scene(features + self.dropout_scene(attended))
        attended, _ = self.condition_attention(x, conditions, conditions, need_weights=False)
        x = self.norm_condition(x + self.dropout_condition(attended))
        x = self.norm_ffn(self.ffn(x))  # no residual around the FFN (methods.md §2.3)
        scale, shift = self.modulation(time_embedding)[:, None].chunk(2, dim=-1)
        x = x * (1 + scale) + shift
        offsets = self.reg(x).reshape(points.shape)
        return x, self.cls(x).squeeze(-1), points + offsets


class DiffusionDecoder(nn.Module):
    """The cascade: (points (B, K, 8, 2) metres, timesteps (B,), scene tokens (B, S, D), nav and
    ego tokens (B, 2, D)) → last features (B, K, D), cls (L, B, K), reg (L, B, K, 8, 2)."""

    def __init__(self, dim: int, heads: int, layers: int, dropout: float) -> None:
        super().__init__()
        self.dim = dim
        self.query = nn.Sequential(
            nn.Linear(NUM_POSES * WAYPOINT_EMBED, dim), nn.ReLU(), nn.LayerNorm(dim),
            nn.Linear(dim, dim),
        )  # fmt: skip
        self.time = nn.Sequential(
            nn.Linear(dim, FFN_EXPANSION * dim), nn.Mish(), nn.Linear(FFN_EXPANSION * dim, dim)
        )
        self.layers = nn.ModuleList(
            DiffusionDecoderLayer(dim, heads, dropout) for _ in range(layers)
        )

    def forward(
        self,
        points: torch.Tensor,
        timesteps: torch.Tensor,
        scene_tokens: torch.Tensor,
        conditions: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        time_embedding = self.time(timestep_embedding(timesteps, self.dim))
        features = self.query(waypoint_embedding(points))
        cls, reg = [], []
        for index, layer in enumerate(self.layers):
            if index:  # the refined points re-enter as a query embedding (module docstring)
                features = features + self.query(waypoint_embedding(points))
            features, logits, regressed = layer(
                features, points, scene_tokens, conditions, time_embedding
            )
            cls.append(logits)
            reg.append(regressed)
            points = regressed.detach()  # methods.md §2.3: the next layer's reference points
        return features, torch.stack(cls), torch.stack(reg)


@GENERATORS.register("diffusion")
class DiffusionGenerator(nn.Module):
    """(scene tokens (B, S, D), nav (B, D), ego (B, D), α (B, K)) → the K anchors' denoised modes:
    h (B, K, D), p (B, K, 8, 2), x (B, K, d), α (B, K) per anchor, best (B, 8, 2), diffusion."""

    proposal_loss = "diffusion"  # components/losses/diffusion.py trains it (drift/train/module.py)
    decodes_proposals = True  # p: the denoised modes
    count_arg = "anchors_count"  # one proposal per anchor: K is fixed by this argument
    noise_dim = NUM_POSES * 2  # ε of one anchor, in the normalized box
    # checked when the config is built (drift/ranges.py)
    ARG_RANGES = {"anchors_count": COUNT, "layers": COUNT, "heads": COUNT, "dropout": FRACTION}

    def __init__(
        self,
        dim: int,
        pca: nn.Module,
        anchors: np.ndarray | torch.Tensor | None = None,
        slot_alphas: tuple[float, ...] | None = None,
        anchors_count: int = DEFAULT_ANCHORS,
        layers: int = 2,
        heads: int = 4,
        dropout: float = DROPOUT,
    ) -> None:
        super().__init__()
        count = int(anchors_count)
        if count < 1 or layers < 1 or dim % 2:
            raise ConfigError(
                f"generator diffusion: anchors_count {anchors_count} and layers {layers} must be "
                f"positive and the width {dim} even"
            )
        if anchors is None:
            anchor_tensor = pca_anchors(pca, count)
        else:
            anchor_tensor = torch.as_tensor(anchors, dtype=torch.float32).reshape(-1, NUM_POSES, 2)
        if anchor_tensor.shape[0] != count:
            raise AnchorCountError(
                f"generator diffusion: {anchor_tensor.shape[0]} fitted anchors, but "
                f"model.generator.args.diffusion.anchors_count={count}; refit them in a new run "
                "directory"
            )
        self.register_buffer("anchors", anchor_tensor.clone())
        if slot_alphas is not None and len(slot_alphas) != count:
            raise AnchorCountError(
                f"generator diffusion has {count} anchors (model.generator.args.diffusion."
                f"anchors_count) but model.alpha_groups has {len(slot_alphas)} slots: set "
                f"model.alpha_groups.counts to sum to {count}"
            )
        # the per-anchor α and the schedule follow from the config: not part of the state dict
        slots = None if slot_alphas is None else torch.tensor([float(a) for a in slot_alphas])
        self.register_buffer("slot_alphas", slots, persistent=False)
        self.register_buffer("alphas_cumprod", alphas_cumprod(), persistent=False)
        # the normalization box on the module's device, float32 (a new_tensor per call would be
        # a small host-to-device copy each time on a GPU)
        self.register_buffer("norm_offset", torch.tensor(NORM_OFFSET), persistent=False)
        self.register_buffer("norm_range", torch.tensor(NORM_RANGE), persistent=False)
        self.decoder = DiffusionDecoder(dim, heads, layers, dropout)
        self.pca = pca

    @classmethod
    def tiny_kwargs(cls) -> dict:
        return {"anchors_count": 6, "heads": 2}  # the registry tests' K = 6 proposals

    def _alpha(self, alpha: torch.Tensor, batch: int) -> torch.Tensor:
        """(B, K) the per-anchor α: the inference slot's, else the input α when it has K."""
        k = self.anchors.shape[0]
        if self.slot_alphas is not None:
            return self.slot_alphas.to(alpha).expand(batch, -1)
        if alpha.shape[-1] != k:
            raise AnchorCountError(
                f"generator diffusion without slot_alphas needs one α per anchor ({k}), got "
                f"{alpha.shape[-1]}"
            )
        return alpha

    def encode(self, positions: torch.Tensor) -> torch.Tensor:
        """(..., 8, 2) → (..., d) PCA coefficients x = (p − μ) Uᵀ (drift/model/pca.py)."""
        flat = positions.flatten(-2) - self.pca.mean
        return flat @ self.pca.components.T

    def forward(
        self,
        scene_tokens: torch.Tensor,
        nav: torch.Tensor,
        ego: torch.Tensor,
        alpha: torch.Tensor,
        noise: torch.Tensor | None = None,
    ) -> dict:
        batch, k = scene_tokens.shape[0], self.anchors.shape[0]
        if not self.training and alpha.shape[-1] != k:
            raise AnchorCountError(
                f"generator diffusion predicts its {k} anchors' modes, but the inference set has "
                f"{alpha.shape[-1]} proposals: set model.inference.counts to sum to {k}"
            )
        out_alpha = self._alpha(alpha, batch)
        device = scene_tokens.device
        if noise is None:
            noise = torch.randn(batch, k, NUM_POSES, 2, device=device)
        elif noise.shape != (batch, k, self.noise_dim):
            raise ValueError(
                f"generator diffusion: noise {tuple(noise.shape)}, expected {(batch, k, self.noise_dim)}"
            )
        noise = noise.reshape(batch, k, NUM_POSES, 2).to(scene_tokens.dtype)
        box = (self.norm_offset, self.norm_range)
        anchors = normalize(self.anchors, *box).expand(batch, -1, -1, -1)
        conditions = torch.stack([nav, ego], dim=1)
        cumprod = self.alphas_cumprod
        if self.training:
            timesteps = torch.randint(0, TRUNCATED_STEPS, (batch,), device=device)
            sample = add_noise(anchors, noise, timesteps, cumprod).clamp(-1.0, 1.0)
            points = denormalize(sample, *box)
            features, cls, reg = self.decoder(points, timesteps, scene_tokens, conditions)
        else:
            start = torch.full((batch,), INFERENCE_NOISE_STEP, device=device, dtype=torch.long)
            sample = add_noise(anchors, noise, start, cumprod)
            for index, step in enumerate(INFERENCE_STEPS):
                points = denormalize(sample.clamp(-1.0, 1.0), *box)
                timesteps = torch.full((batch,), step, device=device, dtype=torch.long)
                features, cls, reg = self.decoder(points, timesteps, scene_tokens, conditions)
                if index + 1 < len(INFERENCE_STEPS):  # the DDIM update between the two calls
                    sample = ddim_step(normalize(reg[-1], *box), step, sample, cumprod)
        positions = reg[-1]
        best = positions[torch.arange(batch, device=device), cls[-1].argmax(dim=-1)]
        return {
            "h": features,
            "x": self.encode(positions),
            "p": positions,
            "alpha": out_alpha,
            "best": best,
            "diffusion": {
                "cls": cls,
                "reg": reg,
                "anchors": self.anchors,
                "points": points,
                "timesteps": timesteps,
            },
        }
