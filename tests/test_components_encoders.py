"""Every registered encoder: shape, dtype, finiteness, determinism, gradient flow, batch 1."""

from __future__ import annotations

import pytest
import torch

from drift.registry import ENCODERS


def example_input(encoder: torch.nn.Module, batch: int) -> torch.Tensor:
    """A random batch of the input the encoder reads (its ``reads``, drift/train/data.py)."""
    if encoder.reads == "bev":  # a 0/1 raster of the encoder's spec (drift/data/bev.py)
        return (torch.rand(batch, *encoder.spec.shape) < 0.2).float()
    assert encoder.reads == "frames"
    return torch.rand(batch, 4, 3, 36, 64)


@pytest.mark.parametrize("name", ENCODERS.names())
def test_encoder_contract(name: str) -> None:
    factory = ENCODERS.get(name)
    torch.manual_seed(0)
    encoder = factory(**factory.tiny_kwargs())
    frames = example_input(encoder, 1)
    tokens = encoder(frames)
    assert tokens.ndim == 3 and tokens.shape[0] == 1 and tokens.dtype == torch.float32
    assert torch.isfinite(tokens).all()
    torch.manual_seed(0)
    again = factory(**factory.tiny_kwargs())
    assert torch.equal(again(frames), tokens)  # same seed, same weights, same output
    tokens.square().mean().backward()
    grads = [p.grad for p in encoder.parameters() if p.requires_grad]
    assert grads and all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads)
    batch = encoder(example_input(encoder, 3))
    assert batch.shape == (3, *tokens.shape[1:])
