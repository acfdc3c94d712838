"""`bev_semantic`: an auxiliary BEV-semantic loss on the scene tokens, as TransFuser trains with.

TransFuser (and the planners built on it) add a BEV semantic segmentation head to the scene
features and train it next to the plan, so that the encoder learns to see the map and the agents:
DiffusionDrive weighs it 14 × (methods.md §2.4, "14 × BEV semantic cross-entropy"), MeanFuser
1.0 (methods.md §3, "Loss weights (config): … BEV semantic 1.0"). Here the head is owned by the
loss (a module with parameters, trained with the planner and saved in the Lightning checkpoint,
never in the planner's ``model.pt``), so the planner that predicts is unchanged:

    scene tokens (B, N, D) = outputs["scene"]
      → one learned query per cell of a rows × cols grid, one cross-attention over the tokens
        (nn.MultiheadAttention), residual + LayerNorm, a linear layer
      → logits (B, C, rows, cols), C = len(channels)
    target: batch["bev"] (B, 10, H, W) 0/1 (drift/data/bev.py), the chosen channels, max-pooled
      to the grid (a cell is positive when any of its pixels is)
    loss: binary cross-entropy with logits, mean over batch × cells × channels, optional
      per-channel positive weights

Why multi-label BCE and not TransFuser's cross-entropy: TransFuser's target is a label map (one
class per pixel, later classes drawn over earlier ones), ours is multi-hot (drift/data/bev.py: a
car on the road keeps both layers), so each channel is its own binary problem.

Channels (``channels``, names of ``drift.data.bev.BEV_CHANNELS``): by default TransFuser's six
classes, the static map (road, walkways, centerline, static_objects) and the current agents
(vehicles, pedestrians): what a camera sees at the current frame. Not by default: ``route``
(navigation input, not visible in the images; the planner gets it as the driving command) and
the three ``agents_-…s`` history channels (where agents were, a motion target TransFuser's map
does not have); both may be named.

The target is a raster of the derived-data cache at ``height`` … ``lateral_m`` (BevSpec; the
default is the bev encoder's 64 × 64 px over 64 m), so a 16 × 16 grid has 4 m cells. With the
``bev`` encoder the raster is the encoder's own input and the specs must agree (one raster file
per cache). A camera encoder still reads only its frames; the raster is a target.

Usage (off by default: no stage weighs it, and an unweighted ``losses.bev_semantic`` section is
left out of config hashes, drift/config.py ``hash_form``, so no existing run's hash changes)::

    drift-train --profile cpu ... --set losses.stage2_weights.bev_semantic=1.0
    # stage 1 too (the camera encoder's projection learns there; its backbone is frozen):
    #   --set losses.stage1_weights.bev_semantic=1.0

The head restarts in each stage (stage 2 starts from the stage-1 planner, as its optimizer does).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn

from drift.data.bev import BEV_CHANNELS, CHANNEL, BevSpec
from drift.errors import ConfigError, DriftError
from drift.ranges import COUNT, NONNEG, POSITIVE, ranged
from drift.registry import LOSSES

DEFAULT = BevSpec()  # the raster's defaults live in one place: drift/data/bev.py
# TransFuser's bev_semantic_classes 1–6 (drift/data/bev.py): the static map and current agents
TRANSFUSER_CHANNELS = BEV_CHANNELS[:6]


@dataclass
class BevSemanticLossConfig:
    """``losses.bev_semantic``: the BEV semantic head and its raster target (BevSemanticLoss)."""

    # added after runs were hashed: the section counts in a config hash only while a stage
    # weighs the loss (drift/config.py hash_form), so the profiles' hashes stay as they were
    hashed_when_unweighted: ClassVar[bool] = False

    enabled: bool = True
    # 16 × 16 cells of 4 m over the default 64 m raster: coarse, cheap on a CPU
    grid_rows: int = ranged(16, COUNT)
    grid_cols: int = ranged(16, COUNT)
    head_width: int = ranged(64, COUNT)  # the head's query width (the cpu planner's is 128)
    attention_heads: int = ranged(4, COUNT)
    channels: list[str] = field(default_factory=lambda: list(TRANSFUSER_CHANNELS))
    # BCE positive weight per channel (same order as channels); empty: 1 for each
    pos_weight: list[float] = ranged(list, POSITIVE)
    # the target raster (drift/data/bev.py BevSpec)
    height: int = ranged(DEFAULT.height, COUNT)
    width: int = ranged(DEFAULT.width, COUNT)
    ahead_m: float = ranged(DEFAULT.ahead_m, POSITIVE)
    behind_m: float = ranged(DEFAULT.behind_m, NONNEG)
    lateral_m: float = ranged(DEFAULT.lateral_m, POSITIVE)


@LOSSES.register("bev_semantic", config=BevSemanticLossConfig)
class BevSemanticLoss(nn.Module):
    """Scene tokens → BEV semantic logits, multi-label BCE against the raster (module docstring).

    ``scene_dim``: the width D of ``outputs["scene"]`` (the planner's ``model.dim``, given by
    drift/train/module.py ``create_losses``)."""

    target_input = "bev"  # the batch input it needs as its target (drift/train/run.py)

    def __init__(
        self,
        scene_dim: int = 128,
        grid_rows: int = 16,
        grid_cols: int = 16,
        head_width: int = 64,
        attention_heads: int = 4,
        channels: list[str] | tuple[str, ...] = TRANSFUSER_CHANNELS,
        pos_weight: list[float] | tuple[float, ...] = (),
        height: int = DEFAULT.height,
        width: int = DEFAULT.width,
        ahead_m: float = DEFAULT.ahead_m,
        behind_m: float = DEFAULT.behind_m,
        lateral_m: float = DEFAULT.lateral_m,
    ) -> None:
        super().__init__()
        unknown = [c for c in channels if c not in CHANNEL]
        if unknown or not channels or len(set(channels)) != len(channels):
            raise ConfigError(
                f"losses.bev_semantic.channels={list(channels)}: name each of "
                f"{', '.join(BEV_CHANNELS)} at most once (at least one)"
            )
        if pos_weight and len(pos_weight) != len(channels):
            raise ConfigError(
                f"losses.bev_semantic.pos_weight has {len(pos_weight)} values for "
                f"{len(channels)} channels; give one per channel or none"
            )
        if head_width % attention_heads:
            raise ConfigError(
                f"losses.bev_semantic: head_width {head_width} is not divisible by "
                f"attention_heads {attention_heads}"
            )
        self.spec = BevSpec(height, width, ahead_m, behind_m, lateral_m)
        if grid_rows > self.spec.height or grid_cols > self.spec.width:
            raise ConfigError(
                f"losses.bev_semantic: grid {grid_rows}×{grid_cols} is finer than the raster "
                f"{self.spec.height}×{self.spec.width}; lower grid_rows / grid_cols"
            )
        self.channels = tuple(channels)
        self.grid = (int(grid_rows), int(grid_cols))
        self.register_buffer("channel_index", torch.tensor([CHANNEL[c] for c in channels]))
        self.register_buffer(
            "pos_weight", torch.tensor(list(pos_weight) or [1.0] * len(channels)).float()
        )
        self.queries = nn.Parameter(torch.zeros(grid_rows * grid_cols, head_width))
        nn.init.normal_(self.queries, std=0.02)
        self.attention = nn.MultiheadAttention(
            head_width, attention_heads, kdim=scene_dim, vdim=scene_dim, batch_first=True
        )
        self.norm = nn.LayerNorm(head_width)
        self.classify = nn.Linear(head_width, len(channels))

    def logits(self, scene: torch.Tensor) -> torch.Tensor:
        """scene tokens (B, N, D) → logits (B, C, rows, cols)."""
        queries = self.queries.expand(scene.shape[0], -1, -1)
        attended, _ = self.attention(queries, scene, scene, need_weights=False)
        cells = self.classify(self.norm(queries + attended))  # (B, rows·cols, C)
        return cells.transpose(1, 2).reshape(scene.shape[0], -1, *self.grid)

    def target(self, bev: torch.Tensor) -> torch.Tensor:
        """raster (B, 10, H, W) 0/1 → the chosen channels max-pooled to (B, C, rows, cols)."""
        if tuple(bev.shape[1:]) != self.spec.shape:
            raise DriftError(
                f"bev_semantic loss: raster {tuple(bev.shape[1:])} in the batch, built for "
                f"{self.spec.shape} (channels, height, width); the dataset's BEV spec differs"
            )
        chosen = bev.float().index_select(1, self.channel_index)
        return F.adaptive_max_pool2d(chosen, self.grid)

    def __call__(self, outputs: dict, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
        """The Loss contract's call (drift/registry.py), through nn.Module's (hooks kept)."""
        return super().__call__(outputs, batch)

    def forward(self, outputs: dict, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
        """outputs["scene"] (B, N, D); batch["bev"] (B, 10, H, W) → (scalar loss, logged floats:
        the loss and the mean IoU at logit 0 over the channels present in the batch)."""
        if "scene" not in outputs or "bev" not in batch:
            raise DriftError(
                "bev_semantic loss needs the planner's scene tokens (outputs['scene']) and the "
                "batch's BEV raster (batch['bev']); use it with a planner that encodes a scene"
            )
        scene = outputs["scene"]
        logits = self.logits(scene)
        target = self.target(torch.as_tensor(batch["bev"], device=scene.device)).to(logits.dtype)
        loss = F.binary_cross_entropy_with_logits(
            logits.movedim(1, -1), target.movedim(1, -1), pos_weight=self.pos_weight
        )
        with torch.no_grad():
            predicted, actual = logits > 0, target > 0.5
            union = (predicted | actual).sum(dim=(0, 2, 3)).float()
            inter = (predicted & actual).sum(dim=(0, 2, 3)).float()
            present = actual.any(dim=0).flatten(1).any(dim=1)
            iou = float((inter / union.clamp_min(1))[present].mean()) if present.any() else 0.0
        return loss, {"loss": float(loss.detach()), "iou": iou}

    @classmethod
    def target_spec(cls, args: dict[str, Any]) -> BevSpec:
        """The raster the dataset makes for a loss of these arguments (its ``target_input``)."""
        return BevSpec.from_args(args)
