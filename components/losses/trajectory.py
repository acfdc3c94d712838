"""`trajectory`: the arc-length-weighted L1 imitation loss (paper §III-E, Eq. traj_loss).

    L1_b = (1/T) Σ_t ‖T̂_{b,t} − T^GT_{b,t}‖₁  (paper Eq. traj_loss: |Δx| + |Δy| + |Δθ| per pose)
    ℓ_b  = Σ_{t=1..7} ‖T^GT_{t+1} − T^GT_t‖  (xy; the origin → first-waypoint segment is excluded)
    w_b  = 1 / (γ + ℓ_b), rescaled to mean 1 over the batch, no gradient
    L    = mean_b (w_b · L1_b)

The paper follows Drive-JEPA's ``l1_length_normalized_loss`` (methods.md §4), whose L1_b is the
mean over the 8 poses × 3 channels, a third of the paper's. Where they disagree the paper wins:
``reduction="paper"`` is the default, ``"drive_jepa"`` Drive-JEPA's scale. The stage-2 weights
1 / 0.1 / 0.2 (paper §IV-B) balance the three losses at the paper's scale.

Short ground truths (slow or congested driving) weigh more, so a batch of mostly fast scenes
does not leave the small errors of near-static plans unpunished.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import torch

from drift.errors import ConfigError
from drift.ranges import POSITIVE, one_of, ranged
from drift.registry import LOSSES

# per-pose reduction over (x, y, θ): the paper's L1 norm (Eq. traj_loss) or Drive-JEPA's mean
REDUCTIONS = ("paper", "drive_jepa")


@dataclass
class TrajectoryLossConfig:
    """``losses.trajectory``: the arc-length-weighted L1 (the values are defended below)."""

    enabled: bool = True
    # methods.md §4: Drive-JEPA calls its `alpha` (the paper's γ) with 5.0
    gamma: float = ranged(5.0, POSITIVE)
    wrap_heading: bool = False  # plain θ difference as Drive-JEPA (ArcLengthL1Loss)
    # paper Eq. traj_loss: per pose the L1 norm |Δx| + |Δy| + |Δθ|; "drive_jepa" is Drive-JEPA's
    # mean over the three channels (methods.md §4), a third of the paper's scale
    reduction: str = one_of("paper", REDUCTIONS)


@LOSSES.register("trajectory", config=TrajectoryLossConfig)
class ArcLengthL1Loss:
    """Arc-length-weighted L1 between ``outputs["trajectory"]`` and ``batch["expert"]``.

    - ``gamma`` = 5.0 (methods.md §4): with ℓ ≈ 0 … 80 m, w runs from 1/5 to 1/85, a 17× spread
      between a standing and a fast scene.
    - ``wrap_heading`` = False: the heading error is the plain difference, as in Drive-JEPA and
      as the paper argues (§III-D: headings are locally continuous over the 4 s horizon, the head
      predicts θ = π·tanh(z) ∈ (−π, π) and the local-frame expert heading stays far from ±π but
      for U-turns). True wraps the difference to (−π, π] so a U-turn's expert at +π and a
      prediction at −π cost nothing; it changes only such scenes.
    - ``reduction`` = "paper": each pose's error is |Δx| + |Δy| + |Δθ| (paper Eq. traj_loss),
      averaged over the poses; "drive_jepa" averages the three channels too (methods.md §4),
      giving a third of the paper's value and gradient.
    """

    def __init__(self, cfg: TrajectoryLossConfig | None = None, **changes: Any) -> None:
        """``cfg`` (default: the config's defaults), with ``changes`` of its fields on top."""
        cfg = dataclasses.replace(cfg or TrajectoryLossConfig(), **changes)
        gamma, wrap_heading, reduction = cfg.gamma, cfg.wrap_heading, cfg.reduction
        if gamma <= 0.0:
            raise ConfigError(f"trajectory loss: gamma {gamma} must be positive (w = 1/(γ + ℓ))")
        if reduction not in REDUCTIONS:
            raise ConfigError(
                f"losses.trajectory.reduction={reduction!r}; valid: {', '.join(REDUCTIONS)}"
            )
        self.gamma = float(gamma)
        self.wrap_heading = bool(wrap_heading)
        self.reduction = reduction

    def weights(self, expert: torch.Tensor) -> torch.Tensor:
        """(B, 8, ≥2) expert poses → (B,) weights 1/(γ + ℓ), batch mean 1, detached."""
        expert = expert.detach()
        steps = expert[:, 1:, :2] - expert[:, :-1, :2]  # (B, 7, 2): origin segment excluded
        arc_length = steps.norm(dim=-1).sum(dim=-1)
        w = 1.0 / (self.gamma + arc_length)
        return w / w.mean()

    def __call__(self, outputs: dict, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
        """outputs["trajectory"] (B, 8, 3), batch["expert"] (B, 8, 3) local poses → loss, logs."""
        predicted = outputs["trajectory"]
        expert = torch.as_tensor(batch["expert"], device=predicted.device).to(predicted.dtype)
        if predicted.shape != expert.shape:
            raise ValueError(f"trajectory {tuple(predicted.shape)} vs expert {tuple(expert.shape)}")
        error = predicted - expert
        if self.wrap_heading:  # (−π, π]: −π maps to +π, like the atan2 convention
            heading = error[..., 2]
            wrapped = heading - 2.0 * math.pi * torch.ceil((heading - math.pi) / (2.0 * math.pi))
            error = torch.cat([error[..., :2], wrapped[..., None]], dim=-1)
        per_pose = error.abs().sum(-1) if self.reduction == "paper" else error.abs().mean(-1)
        l1 = per_pose.mean(dim=1)  # (B,) over the poses
        loss = (self.weights(expert) * l1).mean()
        with torch.no_grad():
            ade = error[..., :2].norm(dim=-1).mean()
        return loss, {"loss": loss.item(), "l1": l1.mean().item(), "ade": ade.item()}
