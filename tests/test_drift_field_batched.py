"""The drift field's temperatures share one Sinkhorn pass (components/losses/drift_field.py):
its numbers must be those of one pass per temperature, bit for bit (issue 15: the speed-up may
not move a trained model)."""

from __future__ import annotations

import itertools

import pytest
import torch

from components.losses.drift_field import (
    FieldConfig,
    batch_scale,
    field_at_temperature,
    multi_temperature_field,
    pairwise_distance,
    unit_rms,
)

TEMPERATURES = [0.02, 0.05, 0.2]  # losses.drift's defaults (components/losses/drift.py)
VARIANTS = [
    FieldConfig(kernel, normalization, 20, weighting, self_mask)
    for kernel, normalization, weighting, self_mask in itertools.product(
        ("rbf", "laplace"), ("sinkhorn", "geometric"), ("paper", "official"), (True, False)
    )
]


def per_temperature(x, positives, mask, scale, cfg):  # noqa: ANN001, ANN202
    """The field as one Sinkhorn pass per τ (field_at_temperature), summed as the module does."""
    c = scale / x.shape[-1] ** 0.5
    distance_x = pairwise_distance(x, x) / scale
    distance_pos = pairwise_distance(x, positives) / scale
    has_positive = mask.any(-1)[:, None, None].to(x.dtype)
    total, raw = torch.zeros_like(x), []
    for tau in TEMPERATURES:
        attraction, repulsion = field_at_temperature(
            x / c, positives / c, mask, distance_x, distance_pos, tau, cfg
        )
        v = (attraction - repulsion) * has_positive
        raw.append(v.square().mean())
        total = total + unit_rms(v)
    return total, raw


@pytest.mark.parametrize("cfg", VARIANTS, ids=lambda c: f"{c.kernel}-{c.normalization}-"
                         f"{c.weighting}-{'mask' if c.self_mask else 'nomask'}")  # fmt: skip
@pytest.mark.parametrize("shape", [(32, 32, 1), (32, 32, 32), (3, 7, 5)])
def test_one_pass_over_temperatures_equals_one_pass_each(cfg: FieldConfig, shape: tuple) -> None:
    batch, k, p = shape
    g = torch.Generator().manual_seed(batch * k + p)
    x = torch.randn(batch, k, 8, generator=g)
    positives = torch.randn(batch, p, 8, generator=g) * 2
    mask = torch.rand(batch, p, generator=g) > 0.3
    mask[0] = False  # a scene without positives
    scale = batch_scale(x, [(positives, mask)])
    total, raw = multi_temperature_field(x, positives, mask, scale, TEMPERATURES, cfg)
    expected_total, expected_raw = per_temperature(x, positives, mask, scale, cfg)
    assert torch.equal(total, expected_total)
    assert all(torch.equal(a, b) for a, b in zip(raw, expected_raw, strict=True))
