"""The DRIFT planner: encoder + condition tokens + generator + aggregator (paper §III-A).

Built from registry names only (ARCHITECTURE.md: drift/ never imports a concrete component).
Inputs are a batch dict (drift/train/data.py): the encoder's input ``batch[encoder.reads]``
(frames (B, 4, 3, H, W) float in [0, 1], or the BEV raster (B, C, H, W)), command (B, 4)
one-hot, ego (B, 4) = (vx, vy, ax, ay); :meth:`DriftPlanner.inputs` names what the dataset
must make.

The aggregator gets the generator's ``out["alpha"]``: the input α for `drift` and `none`; for a
generator with fixed proposal slots (`diffusion`: one mode per anchor) the α of each slot,
which the planner passes as the fixed argument ``slot_alphas``. Both the aggregator's α groups
(``group_alphas``) and the slot α come from ``model.alpha_groups``, an architecture setting;
``model.inference`` (the proposal set :meth:`DriftPlanner.propose` runs) is runtime only.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from drift.errors import ConfigError
from drift.model.blocks import mlp
from drift.registry import AGGREGATORS, ENCODERS, GENERATORS

# ego state scales: (vx, vy, ax, ay) in m/s and m/s² brought to O(1) before the token MLP
EGO_SCALE = (10.0, 2.0, 3.0, 3.0)


# constructor arguments the planner sets itself (not config): generators and aggregators.
# anchors: fitted trajectory anchors (K, 8, 2) from the run directory (drift/train/run.py) or
# None; slot_alphas: the α of each slot, group_alphas: the α groups (model.alpha_groups)
FIXED_ARGS = {
    "generator": ("dim", "pca", "latent_dim", "anchors", "slot_alphas"),
    "aggregator": ("dim", "group_alphas"),
}


def check_component_args(registry: Any, part: Any) -> dict:
    """part.args[part.name] after checking every key is a constructor argument (one line)."""
    name = part.name
    args = dict(part.args.get(name) or {})
    parameters = inspect.signature(registry.get(name)).parameters
    fixed = FIXED_ARGS.get(registry.kind, ())
    unknown = sorted(set(args) - set(parameters) | set(args) & set(fixed))
    if unknown:
        valid = ", ".join(p for p in parameters if p not in fixed)
        raise ConfigError(
            f"model.{registry.kind}.args.{name}: {registry.kind} {name!r} takes no argument "
            f"{', '.join(unknown)}; valid: {valid or '(none)'}"
        )
    return args


def create_component(registry: Any, part: Any, **fixed: Any) -> nn.Module:
    """registry.create(part.name, **fixed, **part.args[part.name])."""
    args = check_component_args(registry, part)
    factory = registry.get(part.name)
    parameters = inspect.signature(factory).parameters
    usable = {k: v for k, v in fixed.items() if k in parameters}
    return factory(**usable, **args)


class ConditionTokens(nn.Module):
    """Navigation-command token and ego-state token (paper §III-B), each (B, D)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.nav = nn.Linear(4, dim)  # navsim.md §1.2: one-hot (left, straight, right, unknown)
        self.ego = mlp(4, dim, dim)
        self.register_buffer("ego_scale", torch.tensor(EGO_SCALE))

    def forward(self, command: torch.Tensor, ego: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return self.nav(command.float()), self.ego(ego.float() / self.ego_scale)


class DriftPlanner(nn.Module):
    """frames, command, ego, α (B, K) → {"h", "x", "p", "alpha", "trajectory" (B, 8, 3),
    "scene" (B, S, D): the scene tokens}.

    ``anchors`` (K, 8, 2) or None: the fitted anchors of a generator that takes them. The
    planner owns its inference proposal set (``model.inference``, a runtime setting: no
    parameter depends on it): :meth:`proposal_alpha` is the one place its (B, K) α row is
    built, :meth:`propose` runs the planner on it."""

    proposes = True  # a proposal set: α per proposal, stage 1 trains the generator
    loss_weights = None  # the config's stage weights (drift/train/module.py)

    @classmethod
    def from_config(cls, model_cfg: Any, pca: nn.Module, anchors: Any = None) -> DriftPlanner:
        return cls(model_cfg, pca, anchors=anchors)

    @classmethod
    def inputs(cls, model_cfg: Any) -> dict[str, Any]:
        """{the encoder's batch input: its spec}: {"frames": None} for the camera encoders,
        {"bev": BevSpec} for ``bev`` (the encoder's ``input_spec`` of its arguments)."""
        encoder = ENCODERS.get(model_cfg.encoder.name)
        spec = getattr(encoder, "input_spec", None)
        args = check_component_args(ENCODERS, model_cfg.encoder)
        return {encoder.reads: spec(args) if spec else None}

    def __init__(self, model_cfg: Any, pca: nn.Module, anchors: Any = None) -> None:
        super().__init__()
        inference = model_cfg.inference
        self.inference_set = (
            tuple(float(a) for a in inference.alphas),
            tuple(int(n) for n in inference.counts),
        )
        dim = int(model_cfg.dim)
        self.dim = dim
        self.encoder = create_component(ENCODERS, model_cfg.encoder)
        encoder_dim = getattr(self.encoder, "dim", dim)
        self.scene_projection = nn.Linear(encoder_dim, dim) if encoder_dim != dim else nn.Identity()
        self.conditions = ConditionTokens(dim)
        # architecture (model.alpha_groups), not the runtime inference set: the head's per-α
        # query pools and a fixed-slot generator's slot α do not change with model.inference
        groups = model_cfg.alpha_groups
        self.group_alphas = tuple(float(a) for a in groups.alphas)
        slot_alphas = tuple(inference_alpha(1, groups.alphas, groups.counts)[0].tolist())
        self.generator = create_component(
            GENERATORS, model_cfg.generator, dim=dim, pca=pca, latent_dim=int(model_cfg.latent_dim),
            anchors=anchors, slot_alphas=slot_alphas,
        )  # fmt: skip
        self.aggregator = create_component(
            AGGREGATORS, model_cfg.aggregator, dim=dim, group_alphas=self.group_alphas,
        )  # fmt: skip

    @property
    def noise_dim(self) -> int | None:
        """Size of one proposal's noise vector (drift-predict's per-scene seeds), or None."""
        return getattr(self.generator, "noise_dim", None)

    def proposal_alpha(self, batch_size: int) -> torch.Tensor:
        """(B, K) the inference proposal set on the planner's device (paper §III-D)."""
        device = next(self.parameters()).device
        return inference_alpha(batch_size, *self.inference_set).to(device)

    def propose(
        self, batch: dict, alpha: torch.Tensor | None = None, noise: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """The planner on its proposal set (``alpha`` None) or on a given (B, K) α."""
        if alpha is None:
            alpha = self.proposal_alpha(batch["command"].shape[0])
        return self(batch, alpha, noise)

    @property
    def encoder_pretrained(self) -> bool:
        return bool(getattr(self.encoder, "pretrained", False))

    def scene_tokens(self, inputs: torch.Tensor) -> torch.Tensor:
        """The encoder's input (``batch[self.encoder.reads]``) → scene tokens (B, S, dim)."""
        return self.scene_projection(self.encoder(inputs))

    def forward(
        self,
        batch: dict,
        alpha: torch.Tensor,
        noise: torch.Tensor | None = None,
        aggregate: bool = True,
    ) -> dict[str, torch.Tensor]:
        """``aggregate=False`` skips the Aggregation Head (stage 1 trains the decoder only)."""
        scene = self.scene_tokens(batch[self.encoder.reads])
        nav, ego = self.conditions(batch["command"], batch["ego"])
        out = dict(self.generator(scene, nav, ego, alpha, noise))
        # the generator's α per proposal (module docstring), not necessarily the input α
        alpha_out = out["alpha"]
        out["trajectory"] = (
            self.aggregator(out["h"], alpha_out, scene, nav, ego, out["p"]) if aggregate else None
        )
        out["scene"] = scene  # (B, S, dim): read by auxiliary losses (bev_semantic)
        return out


def inference_alpha(
    batch_size: int, alphas: Sequence[float], counts: Sequence[int]
) -> torch.Tensor:
    """(B, K) the fixed proposal set: counts[i] proposals at alphas[i] (paper §III-D); callers
    outside this module use :meth:`DriftPlanner.proposal_alpha`."""
    if len(alphas) != len(counts) or min(counts, default=0) <= 0:
        raise ConfigError(
            f"model.inference: alphas {list(alphas)} and counts {list(counts)} need equal "
            "lengths and positive counts"
        )
    row = torch.cat([torch.full((int(n),), float(a)) for a, n in zip(alphas, counts, strict=True)])
    return row.expand(batch_size, -1).contiguous()
