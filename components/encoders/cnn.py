"""`cnn`: a small from-scratch convolutional encoder for the CPU profiles.

Each of the 4 history frames goes through the same strided conv stack; every cell of the last
feature map becomes a token, tagged with a learned frame (time) embedding and a 2D position
embedding. Camera history (B, 4, 3, H, W) float in [0, 1] → scene tokens (B, 4·h·w, D).
"""

from __future__ import annotations

import torch
from torch import nn

from drift.model.blocks import cell_tokens, conv_stack
from drift.ranges import COUNT
from drift.registry import ENCODERS

NUM_FRAMES = 4  # navsim.md §1.3: 4 history frames


@ENCODERS.register("cnn")
class CNNEncoder(nn.Module):
    reads = "frames"  # the batch input it encodes (drift/train/data.py)
    # checked when the config is built (drift/ranges.py); frames: of the 4 history frames
    ARG_RANGES = {"dim": COUNT, "channels": COUNT, "max_cells": COUNT, "frames": "[1, 4]"}

    def __init__(
        self,
        dim: int = 128,
        channels: tuple[int, ...] = (32, 64, 96, 128),
        max_cells: int = 256,
        frames: int = NUM_FRAMES,
    ) -> None:
        super().__init__()
        if not 1 <= frames <= NUM_FRAMES:
            raise ValueError(f"cnn frames={frames}: use 1 … {NUM_FRAMES} of the history frames")
        self.frames = frames  # the most recent ones (2: previous + current, as Drive-JEPA)
        self.backbone = conv_stack(3, tuple(channels))  # each block halves the resolution
        self.project = nn.Linear(channels[-1] if channels else 3, dim)
        self.frame_embedding = nn.Parameter(torch.zeros(NUM_FRAMES, dim))
        self.cell_embedding = nn.Parameter(torch.zeros(max_cells, dim))
        nn.init.normal_(self.frame_embedding, std=0.02)
        nn.init.normal_(self.cell_embedding, std=0.02)
        self.dim = dim

    @classmethod
    def tiny_kwargs(cls) -> dict:
        """Smallest sizes for tests (registry-parametrized)."""
        return {"dim": 16, "channels": (8, 16)}

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        """frames (B, 4, 3, H, W) → scene tokens (B, 4·h·w, D)."""
        frames = inputs[:, inputs.shape[1] - self.frames :]
        batch, num_frames = frames.shape[:2]
        features = self.backbone(frames.flatten(0, 1))  # (B·4, C, h, w)
        cells = features.shape[-2] * features.shape[-1]
        tokens = cell_tokens(features, self.project, self.cell_embedding)  # (B·4, h·w, D)
        tokens = (
            tokens.reshape(batch, num_frames, cells, self.dim)
            + self.frame_embedding[:num_frames, None]
        )
        return tokens.reshape(batch, num_frames * cells, self.dim)
