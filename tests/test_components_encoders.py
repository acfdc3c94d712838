"""Every registered encoder: shape, dtype, finiteness, determinism, gradient flow, batch 1."""

from __future__ import annotations

import pytest
import torch

from drift.registry import ENCODERS


@pytest.mark.parametrize("name", ENCODERS.names())
def test_encoder_contract(name: str) -> None:
    factory = ENCODERS.get(name)
    torch.manual_seed(0)
    encoder = factory(**factory.tiny_kwargs())
    frames = torch.rand(1, 4, 3, 36, 64, requires_grad=False)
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
    batch = encoder(torch.rand(3, 4, 3, 36, 64))
    assert batch.shape == (3, *tokens.shape[1:])
