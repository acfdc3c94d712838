"""The latent drift field on small point sets (paper §III-C; methods.md §1.2, §1.10)."""

from __future__ import annotations

import math

import pytest
import torch

from components.losses.drift import DriftLoss
from components.losses.drift_field import (
    FieldConfig,
    batch_scale,
    centroid_weights,
    field_at_temperature,
    log_affinity,
    multi_temperature_field,
    pairwise_distance,
)

VARIANTS = [
    FieldConfig(kernel, normalization, 20, weighting, True)
    for kernel in ("rbf", "laplace")
    for normalization in ("sinkhorn", "geometric")
    for weighting in ("paper", "official")
]
IDS = [f"{c.kernel}-{c.normalization}-{c.weighting}" for c in VARIANTS]
DEFAULT = DriftLoss().field  # losses.drift's defaults (DriftLossConfig, written there once)


def _batch(x: torch.Tensor, expert: torch.Tensor, prior: torch.Tensor) -> dict:
    return {
        "expert_latent": expert,
        "prior_latent": prior,
        "prior_mask": torch.ones(prior.shape[:2], dtype=torch.bool),
    }


@pytest.mark.parametrize("cfg", VARIANTS, ids=IDS)
def test_alpha_one_points_to_expert_alpha_zero_to_prior(cfg: FieldConfig) -> None:
    torch.manual_seed(0)
    x = torch.randn(1, 16, 8) * 0.3  # proposals around the origin
    expert = torch.full((1, 8), 3.0)  # expert far along +1
    prior = torch.randn(1, 32, 8) * 0.3 - 3.0  # prior cloud far along −1
    loss = DriftLoss(kernel=cfg.kernel, normalization=cfg.normalization, weighting=cfg.weighting)
    v_cond, v_unc, _ = loss.fields(x, _batch(x, expert, prior))
    to_expert = expert[:, None, :] - x
    to_prior = prior.mean(1, keepdim=True) - x
    cos = torch.nn.functional.cosine_similarity
    assert (cos(v_cond, to_expert, dim=-1) > 0.5).all()  # α = 1: V_total = V_cond
    assert (cos(v_unc, to_prior, dim=-1) > 0.5).all()  # α = 0: V_total = V_unc


@pytest.mark.parametrize("cfg", VARIANTS, ids=IDS)
def test_field_vanishes_when_samples_equal_the_data(cfg: FieldConfig) -> None:
    """Without the self mask, generated samples equal to the positives give V = 0 exactly
    (attraction and repulsion see identical sets); with it, iid samples of the same
    distribution give a field much weaker than a shifted distribution does."""
    torch.manual_seed(1)
    x = torch.randn(2, 24, 8)
    unmasked = FieldConfig(cfg.kernel, cfg.normalization, 20, cfg.weighting, self_mask=False)
    mask = torch.ones(2, 24, dtype=torch.bool)
    scale = batch_scale(x, [(x, mask)])
    _, raw = multi_temperature_field(x, x.clone(), mask, scale, [0.05], unmasked)
    assert raw[0] < 1e-9  # mean(V²) before the unit-RMS rescaling

    x = torch.randn(4, 256, 2)
    same = torch.randn(4, 256, 2)
    shifted = torch.randn(4, 256, 2) + torch.tensor([2.0, 0.0])
    mask = torch.ones(4, 256, dtype=torch.bool)
    scale = batch_scale(x, [(same, mask), (shifted, mask)])
    dx, c = pairwise_distance(x, x) / scale, scale / 2**0.5

    def mean_field(y: torch.Tensor) -> torch.Tensor:
        attraction, repulsion = field_at_temperature(
            x / c, y / c, mask, dx, pairwise_distance(x, y) / scale, 0.2, cfg
        )
        return (attraction - repulsion).mean(dim=(0, 1))

    assert mean_field(same).norm() < 0.25 * mean_field(shifted).norm()


@pytest.mark.parametrize("cfg", VARIANTS, ids=IDS)
def test_proposals_repel_each_other(cfg: FieldConfig) -> None:
    """A step along the repulsive part spreads a collapsed cluster (every variant); with the
    geometric-mean normalization the repulsion of one proposal points away from its close
    neighbour. (Sinkhorn's equal column marginals make the pointwise direction on a 9-point set
    depend on the far points too, so only the aggregate is checked there.)"""
    mask = torch.ones(1, 1, dtype=torch.bool)
    torch.manual_seed(2)
    cluster = torch.randn(1, 16, 2)
    expert = torch.full((1, 1, 2), 4.0)
    scale = batch_scale(cluster, [(expert, mask)])
    c = scale / 2**0.5
    for tau in (0.05, 0.2):
        _, repulsion = field_at_temperature(
            cluster / c, expert / c, mask, pairwise_distance(cluster, cluster) / scale,
            pairwise_distance(cluster, expert) / scale, tau, cfg,
        )  # fmt: skip
        stepped = cluster - 0.1 * repulsion / repulsion.square().mean().sqrt()
        spread = pairwise_distance(cluster, cluster).mean()
        assert pairwise_distance(stepped, stepped).mean() > spread
    if cfg.normalization != "geometric":
        return
    angles = torch.arange(8) * 2 * math.pi / 8
    ring = torch.stack([angles.cos(), angles.sin()], -1)
    x = torch.cat([ring, ring[:1] + torch.tensor([[0.0, 0.1]])])[None]  # 8 is next to 0
    scale = batch_scale(x, [(expert, mask)])
    c = scale / 2**0.5
    _, repulsion = field_at_temperature(
        x / c, expert / c, mask, pairwise_distance(x, x) / scale,
        pairwise_distance(x, expert) / scale, 0.2, cfg,
    )  # fmt: skip
    apart = x[0, 8] - x[0, 0]
    assert (-repulsion[0, 0] * apart).sum() < 0  # 0 is pushed away from 8
    assert (-repulsion[0, 8] * apart).sum() > 0  # 8 is pushed away from 0


def test_loss_gradient_is_minus_two_v_and_alpha_mixes_fields() -> None:
    torch.manual_seed(3)
    x = torch.randn(2, 8, 8, requires_grad=True)
    expert = torch.randn(2, 8)
    prior = torch.randn(2, 32, 8)
    batch = _batch(x, expert, prior)
    loss = DriftLoss()
    alpha = torch.rand(2, 8)
    value, logs = loss({"x": x, "alpha": alpha}, batch)
    value.backward()
    v_cond, v_unc, _ = loss.fields(x, batch)
    v_total = v_unc + alpha[..., None] * (v_cond - v_unc)
    scale = logs["drift/scale"]
    c = scale / 8**0.5
    expected = -2 * v_total / c / x.numel()  # d/dx mean((x/c − sg(x/c + V))²)
    assert torch.allclose(x.grad, expected, atol=1e-6)
    assert value.item() == pytest.approx(v_total.square().mean().item(), rel=1e-5)
    for tau in (0.02, 0.05, 0.2):
        assert logs[f"drift/raw_cond_tau{tau:g}"] > 0 and logs[f"drift/raw_unc_tau{tau:g}"] > 0


def test_padded_prior_and_scene_without_prior() -> None:
    """Padded prior rows are ignored; a scene with no prior falls back to V_unc = V_cond."""
    torch.manual_seed(4)
    x = torch.randn(2, 8, 8)
    expert = torch.randn(2, 8)
    prior = torch.randn(2, 32, 8)
    mask = torch.ones(2, 32, dtype=torch.bool)
    mask[0, 10:] = False
    mask[1, :] = False
    loss = DriftLoss()
    batch = {"expert_latent": expert, "prior_latent": prior, "prior_mask": mask}
    v_cond, v_unc, _ = loss.fields(x, batch)
    assert torch.isfinite(v_unc).all()
    assert torch.equal(v_unc[1], v_cond[1])
    garbage = prior.clone()
    garbage[0, 10:] = 1e3  # padded rows must not matter
    _, v_unc_garbage, _ = loss.fields(x, {**batch, "prior_latent": garbage})
    assert torch.allclose(v_unc_garbage[0], v_unc[0], atol=1e-4)


def test_unknown_choice_is_refused() -> None:
    with pytest.raises(ValueError, match="valid: rbf, laplace"):
        FieldConfig("cosine", "sinkhorn", 20, "paper", True)


def _probe_clouds() -> dict[str, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """32 scenes × 32 proposals in d = 8 (issue 12 D): experts and 32 prior latents ~ N(0, 3²),
    proposals either a σ = 1.5 cloud whose centre sits 2σ per coordinate off the expert, or a
    wide σ = 4 cloud around it. (x, expert (B, 1, d), prior (B, 32, d)) per case."""
    g = torch.Generator().manual_seed(0)
    expert = torch.randn(32, 1, 8, generator=g) * 3.0
    prior = torch.randn(32, 32, 8, generator=g) * 3.0
    direction = torch.nn.functional.normalize(torch.randn(32, 1, 8, generator=g), dim=-1)
    offset = expert + 1.5 * (2.0 * 8**0.5 * direction + torch.randn(32, 32, 8, generator=g))
    wide = expert + 4.0 * torch.randn(32, 32, 8, generator=g)
    return {"offset": (offset, expert, prior), "wide": (wide, expert, prior)}


@pytest.mark.parametrize("case", ["offset", "wide"])
def test_no_proposal_loses_its_attraction_at_low_temperature(case: str) -> None:
    """Paper Eq. 4 row-normalizes the positive weights: they sum to 1 for every proposal, also
    at τ = 0.02 in float32 where all of a proposal's affinities to the expert underflow. (Dividing
    the clamped exponentials left 32 % / 5 % of these proposals with a weight sum < 0.5.)"""
    x, expert, prior = _probe_clouds()[case]
    one = torch.ones(32, 1, dtype=torch.bool)
    prior_mask = torch.ones(32, 32, dtype=torch.bool)
    scale = batch_scale(x, [(expert, one), (prior, prior_mask)])
    c = scale / 8**0.5
    xn, en = x / c, expert / c
    dx, de = pairwise_distance(x, x) / scale, pairwise_distance(x, expert) / scale
    attraction, _ = field_at_temperature(xn, en, one, dx, de, 0.02, DEFAULT)
    to_expert = en - xn  # one positive: attraction = (Σ_m w_m) (y − x)
    weight_sum = (attraction * to_expert).sum(-1) / to_expert.square().sum(-1)
    assert (weight_sum - 1).abs().max() < 1e-5
    # V_unc's 32 positives: the row-normalized weights sum to 1 as well
    dp = pairwise_distance(x, prior) / scale
    logits = -torch.cat([dx + 100 * torch.eye(32), dp], -1).square() / 0.02
    mask = torch.ones(32, 64, dtype=torch.bool)
    cfg = DEFAULT
    _, w_pos = centroid_weights(log_affinity(logits, mask, cfg), mask, 32, cfg)
    assert (w_pos.sum(-1) - 1).abs().max() < 1e-5
