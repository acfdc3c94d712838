"""`vjepa2`: the V-JEPA 2 video ViT of Hugging Face ``transformers`` as the scene encoder.

Camera history (B, 4, 3, H, W) float in [0, 1] → scene tokens (B, S, D). The last ``frames``
history frames (default 2: previous + current, as Drive-JEPA feeds its tubelet-2 ViT, methods.md
§4) are resized, ImageNet-normalised (the VJEPA2 video processor's mean / std, methods.md §5) and
encoded with the predictor skipped; the final-LayerNorm tokens (``last_hidden_state``) are
optionally average-pooled over the spatial token grid and linearly projected to the planner width.
S = (frames / tubelet) · (grid_h / pool) · (grid_w / pool).

Input geometry, ``input_shape``:
- ``"square"`` (default): frames are squashed (aspect not kept, the whole field of view kept) to
  crop_size × crop_size, the only shape whose RoPE positions the HF port computes right
  (methods.md §5 RoPE caveat: it derives height and width ids from crop_size // patch_size).
- ``"native"``: frames are resized to ``native_size`` (h, w), multiples of the patch size, and the
  encoder's attention layers get height / width ids of the true h/p × w/p grid, as the original
  ``facebookresearch/vjepa2`` RoPEAttention computes them from the input (``H_patches``,
  ``W_patches``); Drive-JEPA feeds 256 × 512 that way (methods.md §4). The HF port has no hook for
  the grid, so each encoder attention module gets an instance-level ``get_position_ids`` bound to
  the fixed grid (:func:`grid_position_ids`); the class and the weights stay untouched.

Weights: ``weights`` is a local folder in HF format (config.json + model.safetensors, what
``save_pretrained`` writes), loaded offline; ``config`` builds a randomly initialised model (tests,
from-scratch runs). Only the encoder half of ``VJEPA2Model`` is kept (``self.backbone``); the
predictor is dropped, since features never use it and its parameters would never get gradients.
Stage 1 freezes a pretrained encoder: when ``self.pretrained`` is True, freeze ``self.backbone``
and keep ``self.project`` (and nothing else here is trainable) learning, as Drive-JEPA's
perception-free planner trains its Linear 1024 → 256 on a frozen ViT (methods.md §4).

``transformers`` is the optional ``vjepa`` extra: it is imported in the constructor only, so the
registry can import this module without it.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from drift.errors import ConfigError, DriftError
from drift.ranges import COUNT
from drift.registry import ENCODERS

NUM_HISTORY_FRAMES = 4  # navsim.md §1.3: 4 history frames, index 3 the current one
IMAGENET_MEAN = (0.485, 0.456, 0.406)  # methods.md §5: VJEPA2VideoProcessor uses ImageNet mean
IMAGENET_STD = (0.229, 0.224, 0.225)  # methods.md §5: ... and std
INPUT_SHAPES = ("square", "native")

# methods.md §5: tiny random config for unit tests (head_dim 24 → three RoPE chunks of 8)
TINY_CONFIG: dict[str, Any] = {
    "hidden_size": 48,
    "num_attention_heads": 2,
    "num_hidden_layers": 2,
    "mlp_ratio": 2.0,
    "patch_size": 8,
    "crop_size": 32,
    "frames_per_clip": 2,
    "tubelet_size": 2,
    "pred_hidden_size": 24,
    "pred_num_attention_heads": 2,
    "pred_num_hidden_layers": 1,
    "pred_num_mask_tokens": 2,
    "num_pooler_layers": 1,
}

# methods.md §5: the ViT-L of facebook/vjepa2-vitl-fpc64-256 (hidden 1024, 24 layers, 16 heads,
# mlp 4, patch 16, crop 256, tubelet 2), ~0.3B encoder parameters, for a randomly initialised
# paper-size encoder (latency benchmarks: the time does not depend on the weights). The predictor
# is dropped by the encoder, so it is built as small as allowed; frames_per_clip only matters for
# pretraining ("does not impact inference", methods.md §5).
VITL_CONFIG: dict[str, Any] = {
    "hidden_size": 1024,
    "num_attention_heads": 16,
    "num_hidden_layers": 24,
    "mlp_ratio": 4.0,
    "patch_size": 16,
    "crop_size": 256,
    "frames_per_clip": 2,
    "tubelet_size": 2,
    "pred_hidden_size": 24,
    "pred_num_attention_heads": 2,
    "pred_num_hidden_layers": 1,
    "pred_num_mask_tokens": 2,
    "num_pooler_layers": 1,
}


def grid_position_ids(
    attention: nn.Module,
    grid_height: int,
    grid_width: int,
    x: torch.Tensor,
    masks: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(frame, height, width) RoPE ids of tokens laid out frame-major on a grid_height × grid_width
    grid, row-major inside a frame (Conv3d patch order). Same signature and id layout as
    ``VJEPA2RopeAttention.get_position_ids`` with its square grid replaced by the true one.

    x: (B, N, C) hidden states (only N is used); masks: (B, N') token indices or None.
    """
    if masks is not None:
        ids = masks.unsqueeze(1).repeat(1, attention.num_attention_heads, 1)
    else:
        ids = torch.arange(x.size(1), device=x.device)
    tokens_per_frame = grid_height * grid_width
    frame_ids = ids // tokens_per_frame
    in_frame = ids - tokens_per_frame * frame_ids
    height_ids = in_frame // grid_width
    width_ids = in_frame - grid_width * height_ids
    return frame_ids, height_ids, width_ids


def _import_vjepa2() -> tuple[type, type]:
    try:
        from transformers import VJEPA2Config, VJEPA2Model
    except ImportError as error:
        raise DriftError(
            f'encoder "vjepa2" needs transformers with V-JEPA 2 ({error}); '
            'install the extra: pip install -e ".[vjepa]"'
        ) from None
    return VJEPA2Config, VJEPA2Model


def _load_pretrained(model_class: type, weights: str) -> nn.Module:
    """A local HF-format folder → VJEPA2Model (float32), or a one-line DriftError naming it."""
    folder = Path(weights).expanduser()
    if not folder.is_dir():
        raise DriftError(
            f"V-JEPA 2 weights folder {folder} does not exist; point encoder weights at a local "
            "HF-format folder (config.json + model.safetensors)"
        )
    if not (folder / "config.json").is_file():
        raise DriftError(
            f"V-JEPA 2 weights folder {folder} has no config.json; "
            "point encoder weights at a local folder written by save_pretrained"
        )
    try:
        model, info = model_class.from_pretrained(
            # safetensors only: a pytorch_model.bin is a pickle, which could carry code
            # (docs/security.md); save_pretrained writes safetensors by default
            str(folder),
            local_files_only=True,
            output_loading_info=True,
            use_safetensors=True,
        )
    except Exception as error:  # OSError, SafetensorError, ValueError: all mean an unusable folder
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise DriftError(f"cannot load V-JEPA 2 weights from {folder}: {reason}") from None
    missing = sorted(key for key in info["missing_keys"] if key.startswith("encoder."))
    if missing:
        raise DriftError(
            f"V-JEPA 2 weights in {folder} lack {len(missing)} encoder tensors "
            f"(first: {missing[0]}); is it a VJEPA2Model checkpoint?"
        )
    return model.float()


def _build_random(config_class: type, model_class: type, config: dict[str, Any]) -> nn.Module:
    """VJEPA2Config fields → randomly initialised VJEPA2Model, or a one-line ConfigError."""
    unknown = sorted(set(config) - set(config_class().to_dict()))
    if unknown:  # PretrainedConfig would keep a typo as a silent extra attribute
        raise ConfigError(f'encoder "vjepa2" config has unknown VJEPA2Config fields: {unknown}')
    try:
        return model_class(config_class(**config))
    except Exception as error:  # type validation and size checks of transformers / huggingface_hub
        reason = " ".join(str(error).split())
        raise ConfigError(f'encoder "vjepa2" config is invalid: {reason}') from None


@ENCODERS.register("vjepa2")
class VJEPA2Encoder(nn.Module):
    """V-JEPA 2 ViT features as scene tokens (see the module docstring).

    Args:
        weights: local HF-format folder (config.json + model.safetensors); loaded offline.
        config: VJEPA2Config fields for a randomly initialised model; exactly one of the two.
        dim: planner width; a Linear maps the hidden size to it. None keeps the hidden size.
        pool: spatial average pooling of the token grid (Drive-JEPA pools 2×2, methods.md §4).
            Default 1 (no pooling): the aggregator cross-attends to all tokens, and pooling is a
            cost choice for big grids.
        frames: how many of the 4 history frames go in, the most recent ones; a multiple of the
            tubelet size. Default 2 = previous + current, one tubelet (Drive-JEPA, methods.md §4).
        input_shape: "square" (default) or "native" (module docstring).
        native_size: (height, width) in "native" mode, multiples of the patch size. Default None =
            (crop_size, 2·crop_size), Drive-JEPA's 1:2 aspect (256 × 512 at crop 256, methods.md §4).
    """

    reads = "frames"  # the batch input it encodes (drift/train/data.py)
    # checked when the config is built (drift/ranges.py); frames: of the 4 history frames
    ARG_RANGES = {"dim": COUNT, "pool": COUNT, "frames": "[1, 4]", "native_size": COUNT}
    requires = ("transformers",)  # optional dependency (extra "vjepa") a test can importorskip

    def __init__(
        self,
        weights: str | None = None,
        config: dict[str, Any] | None = None,
        dim: int | None = None,
        pool: int = 1,
        frames: int = 2,
        input_shape: str = "square",
        native_size: tuple[int, int] | None = None,
    ) -> None:
        super().__init__()
        if (weights is None) == (config is None):
            raise ConfigError(
                'encoder "vjepa2" needs exactly one of weights= (a local HF folder) '
                "or config= (VJEPA2Config fields)"
            )
        if input_shape not in INPUT_SHAPES:
            raise ConfigError(
                f'encoder "vjepa2" input_shape {input_shape!r} is unknown; valid: square, native'
            )
        config_class, model_class = _import_vjepa2()
        if weights is not None:
            model = _load_pretrained(model_class, weights)
        else:
            model = _build_random(config_class, model_class, config)
        model_config = model.config
        self.pretrained = weights is not None  # stage 1 freezes self.backbone when True
        self.backbone = model.encoder  # VJEPA2Encoder: patch embedding, RoPE ViT, final LayerNorm
        self.hidden_size = int(model_config.hidden_size)
        self.tubelet = int(model_config.tubelet_size)
        patch = int(model_config.patch_size)
        crop = int(model_config.crop_size)

        if crop % patch:
            raise ConfigError(
                f'encoder "vjepa2" crop_size {crop} is not a multiple of patch_size {patch}'
            )
        if not (1 <= frames <= NUM_HISTORY_FRAMES and frames % self.tubelet == 0):
            raise ConfigError(
                f'encoder "vjepa2" frames={frames}: use a multiple of the tubelet size '
                f"{self.tubelet} up to {NUM_HISTORY_FRAMES}"
            )
        self.frames = frames
        self.input_shape = input_shape
        if input_shape == "square":
            if native_size is not None:
                raise ConfigError('encoder "vjepa2" native_size needs input_shape="native"')
            self.size = (crop, crop)
        else:
            self.size = tuple(native_size) if native_size is not None else (crop, 2 * crop)
            if len(self.size) != 2 or any(side <= 0 or side % patch for side in self.size):
                raise ConfigError(
                    f'encoder "vjepa2" native_size {self.size} must be (height, width), '
                    f"positive multiples of the patch size {patch}"
                )
        self.grid = (self.size[0] // patch, self.size[1] // patch)  # tokens per column, per row
        if input_shape == "native":
            for layer in self.backbone.layer:
                layer.attention.get_position_ids = functools.partial(
                    grid_position_ids, layer.attention, *self.grid
                )
        if pool < 1 or self.grid[0] % pool or self.grid[1] % pool:
            raise ConfigError(
                f'encoder "vjepa2" pool={pool} must divide the token grid '
                f"{self.grid[0]}×{self.grid[1]}"
            )
        self.pool = pool
        self.project = nn.Linear(self.hidden_size, dim) if dim is not None else nn.Identity()
        self.dim = dim if dim is not None else self.hidden_size
        # persistent=False: the state dict stays the backbone's + the projection's
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.train()  # from_pretrained returns eval mode; keep the usual nn.Module default

    @classmethod
    def tiny_kwargs(cls) -> dict:
        """Smallest sizes for tests (registry-parametrized): methods.md §5's tiny random config."""
        return {"config": dict(TINY_CONFIG), "dim": 16}

    @classmethod
    def random_init_args(cls, args: dict[str, Any]) -> dict[str, Any]:
        """``args`` for a randomly initialised encoder of the same size (drift-bench latency):
        without weights or config (the paper profile until weights= is set) the ViT-L config."""
        args = dict(args)
        if args.get("weights") is None and args.get("config") is None:
            args.pop("weights", None)
            args["config"] = dict(VITL_CONFIG)
        return args

    def preprocess(self, frames: torch.Tensor) -> torch.Tensor:
        """frames (B, 4, 3, H, W) in [0, 1] → normalised clip (B, frames, 3, h, w), the model's input."""
        if frames.ndim != 5 or frames.shape[1] < self.frames or frames.shape[2] != 3:
            raise ValueError(
                f"vjepa2 expects frames (B, {NUM_HISTORY_FRAMES}, 3, H, W); got {tuple(frames.shape)}"
            )
        clip = frames[:, -self.frames :].float()  # the most recent frames, oldest first
        batch, count = clip.shape[:2]
        images = clip.flatten(0, 1)  # (B·T, 3, H, W)
        if tuple(images.shape[-2:]) != self.size:
            # antialias: bilinear downscaling like the processor's PIL / torchvision resize
            images = F.interpolate(
                images, size=self.size, mode="bilinear", align_corners=False, antialias=True
            )
        images = (images - self.mean) / self.std
        return images.view(batch, count, 3, *self.size)

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        """frames (B, 4, 3, H, W) float in [0, 1] → scene tokens (B, S, D)."""
        clip = self.preprocess(inputs)
        tokens = self.backbone(pixel_values_videos=clip).last_hidden_state  # (B, T'·gh·gw, C)
        if self.pool > 1:
            batch, _, channels = tokens.shape
            height, width = self.grid
            grid = tokens.reshape(-1, height, width, channels).permute(0, 3, 1, 2)
            grid = F.avg_pool2d(grid, self.pool)  # (B·T', C, gh/pool, gw/pool)
            tokens = grid.flatten(2).transpose(1, 2).reshape(batch, -1, channels)
        return self.project(tokens)
