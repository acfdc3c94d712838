"""The LightningModule of both training stages (paper §IV-B).

Stage 1: the DRIFT decoder (with f_ψ) learns from the drift loss alone; the encoder backbone is
frozen (``train.stage1_encoder``: so every row of the component table trains its encoder for
the same stage-2 epochs, as the paper's frozen pretrained ViT does); the Aggregation Head is not
used. Stage 2: everything trains on
1·traj + 0.1·drift + 0.2·road. Both use 32 proposals per scene with α ~ U[0, 1], AdamW and a
cosine schedule (with a short linear warm-up) per stage. ``proposal`` in the stage weights stands
for the generator's own proposal loss (``proposal_loss``, e.g. DiffusionDrive's for `diffusion`).
"""

from __future__ import annotations

import inspect
import math
from typing import Any

import lightning as L
import torch
from omegaconf import DictConfig, OmegaConf

from drift.config import PROPOSAL
from drift.errors import DriftError
from drift.model.build import build_model, planner_class
from drift.model.pca import TrajectoryPCA
from drift.registry import GENERATORS, LOSSES


class NonFiniteLossError(DriftError):
    """A NaN / inf loss: the run stops; the last good checkpoint is kept."""


def proposal_loss(cfg: DictConfig) -> str | None:
    """The loss that trains the generator's proposals: its class attribute ``proposal_loss``
    ("drift" for `drift`, "diffusion" for `diffusion`, None for `none`; "drift" if unset)."""
    return getattr(GENERATORS.get(cfg.model.generator.name), "proposal_loss", "drift")


def stage_weights(cfg: DictConfig, stage: int) -> dict[str, float]:
    """The loss weights of a stage, without disabled losses (``losses.<name>.enabled=false``)."""
    fixed = planner_class(cfg).loss_weights
    if fixed is not None:
        return dict(fixed)  # a planner with its own losses (ego_mlp: its poses only, §5.1)
    weights = cfg.losses.stage1_weights if stage == 1 else cfg.losses.stage2_weights
    own = proposal_loss(cfg)
    out = {}
    for name, weight in weights.items():
        if name != PROPOSAL and name not in cfg.losses:
            raise DriftError(f"losses.stage{stage}_weights names unknown loss {name!r}")
        if name == PROPOSAL:
            # the proposal generator's own loss: none for `none` (nothing to drift, paper
            # Table IV); DiffusionDrive's loss for `diffusion`, at the drift loss's weights
            # (stage 1: 1, stage 2: 0.1): our choice, documented
            if own is None:
                continue
            if own not in cfg.losses:
                raise DriftError(
                    f"generator {cfg.model.generator.name!r} is trained by loss {own!r}, which "
                    "has no losses config"
                )
            name = own
        if cfg.losses[name].enabled and float(weight) > 0:
            out[name] = float(weight)
    return out


def encoder_frozen_in_stage1(cfg: DictConfig, pretrained: bool) -> bool:
    """Whether stage 1 freezes the encoder backbone (``train.stage1_encoder``, drift/config.py)."""
    mode = str(cfg.train.stage1_encoder)
    return mode == "frozen" or (mode == "frozen_if_pretrained" and pretrained)


def create_losses(cfg: DictConfig, names: list[str]) -> dict[str, Any]:
    """The losses of ``names`` from their ``losses.<name>`` sections; a loss that takes
    ``scene_dim`` (a head over the scene tokens: bev_semantic) gets ``model.dim``."""
    losses = {}
    for name in names:
        args = OmegaConf.to_container(cfg.losses[name], resolve=True)
        args.pop("enabled", None)
        if "scene_dim" in inspect.signature(LOSSES.get(name)).parameters:
            args["scene_dim"] = int(cfg.model.dim)
        losses[name] = LOSSES.create(name, **args)
    return losses


class PlannerModule(L.LightningModule):
    def __init__(
        self, cfg: DictConfig, pca: TrajectoryPCA, stage: int, anchors: Any = None
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.stage = stage
        self.model = build_model(cfg, pca, anchors)
        self.weights = stage_weights(cfg, stage)
        if not self.weights:
            raise DriftError(f"stage {stage} has no enabled loss with a positive weight")
        self.losses = create_losses(cfg, list(self.weights))
        # losses with parameters (a head: bev_semantic) train with the planner and are saved in
        # the Lightning checkpoint (exact resume), not in the planner's model.pt (run.py)
        self.loss_heads = torch.nn.ModuleDict(
            {n: loss for n, loss in self.losses.items() if isinstance(loss, torch.nn.Module)}
        )
        self.proposes = bool(self.model.proposes)  # a proposal set: α draws, stage 1
        self.total_steps: int | None = None  # optimizer steps of this stage (drift/train/run.py)
        if self.proposes and stage == 1:
            frozen = encoder_frozen_in_stage1(cfg, self.model.encoder_pretrained)
            # paper §IV-B: the pretrained ViT is frozen; its projection to the planner width
            # (new, untrained) keeps learning, as in Drive-JEPA
            backbone = getattr(self.model.encoder, "backbone", self.model.encoder)
            for p in backbone.parameters():
                p.requires_grad_(not frozen)
            for p in self.model.aggregator.parameters():
                p.requires_grad_(False)  # stage 1 trains the decoder only
        else:
            for p in self.model.parameters():
                p.requires_grad_(True)

    # ---- forward ---------------------------------------------------------------------------
    def training_alpha(self, batch_size: int) -> torch.Tensor:
        if self.cfg.model.train_alpha == "inference_mix":
            return self.model.proposal_alpha(batch_size)
        k = int(self.cfg.model.train_proposals)
        return torch.rand(batch_size, k, device=self.device)  # paper §IV-B: α ~ U[0, 1]

    def _step(self, batch: dict, prefix: str) -> torch.Tensor:
        alpha = self.training_alpha(batch["ego"].shape[0]) if self.proposes else None
        if self.proposes:
            outputs = self.model(batch, alpha, aggregate=self.stage == 2)
        else:
            outputs = self.model(batch, alpha)
        total = batch["ego"].new_zeros(())
        logs: dict[str, float] = {}
        for name, weight in self.weights.items():
            value, extra = self.losses[name](outputs, batch)
            total = total + weight * value
            logs[f"{prefix}/{name}"] = float(value.detach())
            for key, number in extra.items():  # "loss" of road → "train/road/loss"
                logs[f"{prefix}/{key if '/' in key else f'{name}/{key}'}"] = number
        if not torch.isfinite(total):
            terms = ", ".join(f"{k}={v:.4g}" for k, v in logs.items() if "/" in k)
            raise NonFiniteLossError(
                f"non-finite {prefix} loss in stage {self.stage} at epoch {self.current_epoch}, "
                f"step {self.global_step} ({terms}); the last good checkpoint is kept: lower "
                "train.lr or check the inputs, then rerun to resume"
            )
        on_step = prefix == "train"
        size = batch["ego"].shape[0]
        self.log_dict(logs, on_step=on_step, on_epoch=True, batch_size=size)
        self.log(f"{prefix}/loss", total.detach(), on_step=on_step, on_epoch=True,
                 prog_bar=True, batch_size=size)  # fmt: skip
        return total

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        return self._step(batch, "train")

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        self._step(batch, "val")

    # ---- optimization ------------------------------------------------------------------------
    def configure_optimizers(self) -> dict:
        params = [p for p in self.model.parameters() if p.requires_grad]
        params += [p for p in self.loss_heads.parameters() if p.requires_grad]
        # paper §IV-B: AdamW with cosine annealing per stage. foreach: one batched update of all
        # tensors (CUDA's default already); on CPU the same numbers as the per-tensor loop, bit
        # for bit (issue 15: 14.2 → 12.0 ms per cpu-profile step; fused=True would be 3.2 ms but
        # rounds differently)
        optimizer = torch.optim.AdamW(
            params, lr=float(self.cfg.train.lr), weight_decay=float(self.cfg.train.weight_decay),
            foreach=True,
        )  # fmt: skip
        # the run sets total_steps from the sharded loader (Lightning's estimate counts the
        # unsharded one under ddp_spawn, which would stretch the cosine over too many steps)
        total = self.total_steps or max(int(self.trainer.estimated_stepping_batches), 1)
        warmup = int(total * float(self.cfg.train.warmup_fraction))

        def factor(step: int) -> float:
            if step < warmup:
                return (step + 1) / warmup
            progress = (step - warmup) / max(total - warmup, 1)
            return 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))

        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
        return {
            "optimizer": optimizer,
            "lr_scheduler": {"scheduler": scheduler, "interval": "step"},
        }
