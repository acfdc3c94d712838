"""`bev`: a privileged encoder of the rasterized scene (map, route, agent boxes of the history).

It reads the batch's ``bev``: the multi-hot raster of drift/data/bev.py (NAVSIM TransFuser's BEV
semantic classes, the route, the moving agents of the 3 older history frames; the channel list
is ``drift.data.bev.BEV_CHANNELS``), made by the dataset from the scene cache. It sees what a
perfect perception stack would see at the current frame and nothing of the future. One strided
conv stack over the raster (as ``cnn`` over one frame); every cell of the last feature map is a
token with a learned position embedding: (B, C, H, W) float 0/1 → scene tokens (B, h·w, D).

The raster's pixels and extent are arguments (``height``, ``width``, ``ahead_m``, ``behind_m``,
``lateral_m``: drift/data/bev.py ``BevSpec``); the default is 64 × 64 px over 64 m × 64 m,
1 m per pixel, 56 m ahead, 8 m behind, ±32 m (TransFuser: 128 × 256 px at 0.25 m, 32 m ahead,
±32 m: ``--set model.encoder.args.bev='{height: 128, width: 256, ahead_m: 32, behind_m: 0,
max_cells: 512}'``, 16 × 32 tokens).
With 3 conv blocks the default raster gives 8 × 8 = 64 tokens of 8 m × 8 m each.
The profiles name no ``bev`` arguments (a new key under ``model.encoder.args`` would change the
config hash of every camera run): these defaults are the smoke and cpu setting, so
``--set model.encoder.name=bev`` is all either profile needs.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from drift.data.bev import BEV_CHANNELS, BevSpec
from drift.model.blocks import cell_tokens, conv_stack
from drift.ranges import COUNT, NONNEG, POSITIVE
from drift.registry import ENCODERS

DEFAULT = BevSpec()  # the raster's defaults live in one place: drift/data/bev.py


@ENCODERS.register("bev")
class BEVEncoder(nn.Module):
    reads = "bev"  # the batch input it encodes (drift/train/data.py makes it from the cache)
    # checked when the config is built (drift/ranges.py)
    ARG_RANGES = {
        "dim": COUNT, "channels": COUNT, "max_cells": COUNT, "height": COUNT, "width": COUNT,
        "ahead_m": POSITIVE, "behind_m": NONNEG, "lateral_m": POSITIVE,
    }  # fmt: skip

    def __init__(
        self,
        dim: int = 128,  # the cpu profile's planner width: no projection there
        channels: tuple[int, ...] = (16, 32, 64),  # 3 blocks: 64 px → 8 × 8 cells
        max_cells: int = 256,
        height: int = DEFAULT.height,
        width: int = DEFAULT.width,
        ahead_m: float = DEFAULT.ahead_m,
        behind_m: float = DEFAULT.behind_m,
        lateral_m: float = DEFAULT.lateral_m,
    ) -> None:
        super().__init__()
        self.spec = BevSpec(height, width, ahead_m, behind_m, lateral_m)
        self.backbone = conv_stack(len(BEV_CHANNELS), tuple(channels))
        self.project = nn.Linear(channels[-1] if channels else len(BEV_CHANNELS), dim)
        self.cell_embedding = nn.Parameter(torch.zeros(max_cells, dim))
        nn.init.normal_(self.cell_embedding, std=0.02)
        self.dim = dim

    @classmethod
    def input_spec(cls, args: dict[str, Any]) -> BevSpec:
        """The raster the dataset makes for an encoder of these arguments (its ``bev`` input)."""
        return BevSpec.from_args(args)

    @classmethod
    def tiny_kwargs(cls) -> dict:
        """Smallest sizes for tests (registry-parametrized)."""
        return {"dim": 16, "channels": (8, 16), "height": 16, "width": 16}

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        """bev (B, C, H, W) float 0/1 → scene tokens (B, h·w, D)."""
        expected = self.spec.shape
        if tuple(inputs.shape[1:]) != expected:
            raise ValueError(
                f"bev encoder built for rasters {expected} (channels, height, width); got "
                f"{tuple(inputs.shape[1:])}: the dataset's raster spec differs from the encoder's"
            )
        return cell_tokens(self.backbone(inputs.float()), self.project, self.cell_embedding)
