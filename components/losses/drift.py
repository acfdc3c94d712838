"""`drift`: the latent drift loss of the DRIFT decoder (paper §III-C, Eq. latent_drift).

V_cond uses the scene's expert as the positive set, V_unc the scene's 32 map-compatible
trajectories from other scenes (the unconditional prior, paper §IV-A); the negatives of both are
the other generated proposals. V_total = V_unc + α (V_cond − V_unc) with each proposal's own α,
and the loss is ‖x − sg(x + V_total)‖² in normalized coordinates (methods.md §1.10 step 4).

The normalized loss stays roughly constant by construction (methods.md §0.4): the logged raw
mean(V_τ²) per field and temperature is what shows convergence.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch

from components.losses.drift_field import (
    KERNELS,
    NORMALIZATIONS,
    WEIGHTINGS,
    FieldConfig,
    batch_scale,
    multi_temperature_field,
)
from drift.ranges import COUNT, POSITIVE, one_of, ranged
from drift.registry import LOSSES


@dataclass
class DriftLossConfig:
    """``losses.drift``: the latent drift field (paper §III-C; methods.md §1.10 lists the open
    choices)."""

    enabled: bool = True
    # paper §III-C: "RBF kernel at temperature τ": exp(−d²/τ); "laplace" is the original
    # Drifting Models kernel exp(−d/τ) (methods.md §0.1)
    kernel: str = one_of("rbf", KERNELS)
    # paper §III-C: "Sinkhorn symmetrization"; "geometric" is the one-step geometric mean of the
    # original Drifting code (methods.md §1.3)
    normalization: str = one_of("sinkhorn", NORMALIZATIONS)
    # methods.md §1.8: 20 in the Sinkhorn-Drifting reference code
    sinkhorn_iters: int = ranged(20, COUNT)
    # Drifting Models' temperatures on mean-1 distances (methods.md §1.3); the paper sums over
    # "multiple temperatures" without naming them
    temperatures: list[float] = ranged(lambda: [0.02, 0.05, 0.2], POSITIVE)
    # paper §III-C formula: row-normalized positive / negative centroids; "official" is the
    # cross-weighted Algorithm 2 of Drifting Models (methods.md §1.2)
    weighting: str = one_of("paper", WEIGHTINGS)
    self_mask: bool = True  # a proposal is not its own negative (methods.md §1.2)


@LOSSES.register("drift", config=DriftLossConfig)
class DriftLoss:
    """outputs: x (B, K, d) PCA coefficients, alpha (B, K); batch: expert_latent (B, d),
    prior_latent (B, U, d), prior_mask (B, U) bool. A scene without any prior trajectory uses
    V_unc = V_cond (its total field is the conditional one)."""

    def __init__(self, cfg: DriftLossConfig | None = None, **changes: Any) -> None:
        """``cfg`` (default: the config's defaults), with ``changes`` of its fields on top."""
        cfg = dataclasses.replace(cfg or DriftLossConfig(), **changes)
        self.field = FieldConfig(
            cfg.kernel, cfg.normalization, cfg.sinkhorn_iters, cfg.weighting, cfg.self_mask
        )
        temperatures = cfg.temperatures
        self.temperatures = [float(t) for t in temperatures]
        if not self.temperatures or min(self.temperatures) <= 0:
            raise ValueError(f"drift temperatures must be positive, got {temperatures}")

    def fields(self, x: torch.Tensor, batch: dict) -> tuple[torch.Tensor, torch.Tensor, dict]:
        """(V_cond, V_unc, raw magnitudes) for latents x (B, K, d), all stop-gradient."""
        with torch.no_grad():
            x = x.detach()
            expert = batch["expert_latent"][:, None, :].to(x.dtype)
            expert_mask = torch.ones(expert.shape[:2], dtype=torch.bool, device=x.device)
            prior = batch["prior_latent"].to(x.dtype)
            prior_mask = batch["prior_mask"].bool()
            # one scale for both fields (methods.md §1.10 open point): V_cond and V_unc are then
            # in the same units and their α-interpolation means what the paper says
            scale = batch_scale(x, [(expert, expert_mask), (prior, prior_mask)])
            v_cond, raw_cond = multi_temperature_field(
                x, expert, expert_mask, scale, self.temperatures, self.field
            )
            v_unc, raw_unc = multi_temperature_field(
                x, prior, prior_mask, scale, self.temperatures, self.field
            )
            no_prior = ~prior_mask.any(-1)
            v_unc = torch.where(no_prior[:, None, None], v_cond, v_unc)
        logs = {"drift/scale": float(scale)}
        c2 = float(scale) ** 2 / x.shape[-1]  # normalized → latent metres² (x = c · x̂)
        for tau, rc, ru in zip(self.temperatures, raw_cond, raw_unc, strict=True):
            # raw mean(V_τ²) in the normalized coordinates (what the official code logs) and in
            # latent metres²: the normalized one is scale-free, so it stays flat as the whole
            # batch contracts; the metric one shows that contraction
            logs[f"drift/raw_cond_tau{tau:g}"] = float(rc)
            logs[f"drift/raw_unc_tau{tau:g}"] = float(ru)
            logs[f"drift/raw_cond_m2_tau{tau:g}"] = float(rc) * c2
            logs[f"drift/raw_unc_m2_tau{tau:g}"] = float(ru) * c2
        return v_cond, v_unc, logs | {"_scale": scale}

    def __call__(self, outputs: dict, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
        x = outputs["x"]
        if x is None:  # generator "none": nothing to drift (paper Table IV)
            return outputs["h"].new_zeros(()), {}
        alpha = outputs["alpha"].to(x.dtype)[..., None]  # (B, K, 1)
        v_cond, v_unc, logs = self.fields(x, batch)
        scale = logs.pop("_scale")
        v_total = v_unc + alpha * (v_cond - v_unc)  # paper Eq. latent_drift
        c = scale / x.shape[-1] ** 0.5
        xn = x / c
        target = (xn + v_total).detach()  # sg(x + V_total)
        loss = (xn - target).square().mean()
        logs["drift/loss"] = float(loss.detach())
        return loss, logs
