"""`diffusion`: DiffusionDrive's trajectory loss for the `diffusion` generator (methods.md §2.4).

For every cascade layer of the decoder:
  - the target mode is the anchor nearest the expert (mean L2 over the 8 waypoints, in (x, y));
  - classification: sigmoid focal loss (γ = 2, α = 0.25) of the per-mode logits against the
    one-hot of that mode, mean over the B × K logits (mmdet's ``py_sigmoid_focal_loss`` with
    reduction "mean", as DiffusionDrive's LossComputer), weight 10;
  - regression: L1 between the expert's (x, y) and that mode's regressed positions, mean over
    the B × 8 × 2 numbers, weight 8 (DiffusionDrive also regresses the heading; ours has none:
    the Aggregation Head predicts heading).
The layers' losses are summed. It is the `diffusion` generator's ``proposal_loss``, so it takes
the stage weights' ``proposal`` entry (drift/train/module.py).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F

from drift.ranges import FRACTION, NONNEG, ranged
from drift.registry import LOSSES


@dataclass
class DiffusionLossConfig:
    """``losses.diffusion``: DiffusionDrive's loss of the `diffusion` generator; it is that
    generator's proposal loss, so it takes the stage weights' ``proposal`` entry."""

    enabled: bool = True
    # methods.md §2.4: focal loss on the nearest anchor, weight 10
    cls_weight: float = ranged(10.0, NONNEG)
    # methods.md §2.4: L1 on that mode's regression, weight 8
    reg_weight: float = ranged(8.0, NONNEG)
    focal_gamma: float = ranged(2.0, NONNEG)  # methods.md §2.4: sigmoid focal loss γ = 2
    focal_alpha: float = ranged(0.25, FRACTION)  # methods.md §2.4: sigmoid focal loss α = 0.25


def sigmoid_focal_loss(
    logits: torch.Tensor, targets: torch.Tensor,
    gamma: float = DiffusionLossConfig.focal_gamma,
    alpha: float = DiffusionLossConfig.focal_alpha,
) -> torch.Tensor:  # fmt: skip
    """Mean over all elements of α_t (1 − p_t)^γ · BCE(logits, targets) (Lin et al. 2017)."""
    targets = targets.to(logits.dtype)
    p = logits.sigmoid()
    one_minus_pt = (1 - p) * targets + p * (1 - targets)
    weight = (alpha * targets + (1 - alpha) * (1 - targets)) * one_minus_pt.pow(gamma)
    bce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    return (bce * weight).mean()


def nearest_anchor(expert: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
    """(B, 8, 2) expert positions, (K, 8, 2) anchors → (B,) index of the anchor with the
    smallest mean L2 over the waypoints."""
    distance = (expert[:, None] - anchors[None]).norm(dim=-1).mean(dim=-1)  # (B, K)
    return distance.argmin(dim=-1)


@LOSSES.register("diffusion", config=DiffusionLossConfig)
class DiffusionLoss:
    """outputs["diffusion"]: cls (L, B, K) logits, reg (L, B, K, 8, 2) metres, anchors (K, 8, 2);
    batch["expert"] (B, 8, 3) metres, local frame → (Σ_layers 10·focal + 8·L1, logs)."""

    def __init__(self, cfg: DiffusionLossConfig | None = None, **changes: Any) -> None:
        """``cfg`` (default: the config's defaults), with ``changes`` of its fields on top."""
        cfg = dataclasses.replace(cfg or DiffusionLossConfig(), **changes)
        cls_weight, reg_weight = cfg.cls_weight, cfg.reg_weight
        focal_gamma, focal_alpha = cfg.focal_gamma, cfg.focal_alpha
        self.cls_weight = float(cls_weight)
        self.reg_weight = float(reg_weight)
        self.focal_gamma = float(focal_gamma)
        self.focal_alpha = float(focal_alpha)

    def __call__(self, outputs: dict, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
        diffusion = outputs.get("diffusion")
        if diffusion is None:
            raise ValueError(
                "loss diffusion needs the outputs of generator diffusion (outputs['diffusion'])"
            )
        cls, reg, anchors = diffusion["cls"], diffusion["reg"], diffusion["anchors"]
        expert = torch.as_tensor(batch["expert"], device=reg.device).to(reg.dtype)[..., :2]
        layers, size, modes = cls.shape
        if reg.shape[:3] != (layers, size, modes) or anchors.shape[0] != modes:
            raise ValueError(
                f"loss diffusion: cls {tuple(cls.shape)}, reg {tuple(reg.shape)} and anchors "
                f"{tuple(anchors.shape)} disagree"
            )
        target = nearest_anchor(expert, anchors.to(expert))
        onehot = F.one_hot(target, modes).to(cls.dtype)
        rows = torch.arange(size, device=reg.device)
        total = reg.new_zeros(())
        focal_sum = l1_sum = 0.0
        for layer in range(layers):
            focal = sigmoid_focal_loss(cls[layer], onehot, self.focal_gamma, self.focal_alpha)
            l1 = (reg[layer, rows, target] - expert).abs().mean()
            total = total + self.cls_weight * focal + self.reg_weight * l1
            focal_sum += float(focal.detach())
            l1_sum += float(l1.detach())
        with torch.no_grad():
            last = reg[-1]
            target_ade = (last[rows, target] - expert).norm(dim=-1).mean()
            best = last[rows, cls[-1].argmax(dim=-1)]  # DiffusionDrive's own plan
            best_ade = (best - expert).norm(dim=-1).mean()
            hit = (cls[-1].argmax(dim=-1) == target).float().mean()
        logs = {
            "loss": float(total.detach()),
            "focal": focal_sum,
            "l1": l1_sum,
            "target_ade": float(target_ade),
            "best_ade": float(best_ade),
            "target_hit": float(hit),
        }
        return total, logs
