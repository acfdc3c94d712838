"""Every registered generator and aggregator, and the assembled planner: shapes, finiteness,
gradient flow, determinism at a fixed seed (registry-parametrized)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from drift.config import load_config
from drift.model.build import build_model
from drift.model.pca import TrajectoryPCA
from drift.model.planner import inference_alpha
from drift.registry import AGGREGATORS, GENERATORS, LOSSES

B, K, S, D = 2, 6, 10, 16


def _pca() -> TrajectoryPCA:
    rng = np.random.default_rng(0)
    return TrajectoryPCA.fit(np.cumsum(rng.normal(1.0, 0.3, (64, 8, 2)), axis=1))


def _inputs() -> tuple[torch.Tensor, ...]:
    torch.manual_seed(0)
    alpha = torch.tensor([[0.5] * 4 + [0.9] * 2] * B)
    return torch.randn(B, S, D), torch.randn(B, D), torch.randn(B, D), alpha


@pytest.mark.parametrize("name", GENERATORS.names())
def test_generator_contract(name: str) -> None:
    factory = GENERATORS.get(name)
    torch.manual_seed(0)
    generator = factory(dim=D, pca=_pca().torch_decoder(), **factory.tiny_kwargs())
    scene, nav, ego, alpha = _inputs()
    scene.requires_grad_(True)
    torch.manual_seed(1)
    out = generator(scene, nav, ego, alpha)
    assert out["h"].shape == (B, K, D) and torch.isfinite(out["h"]).all()
    assert (out["p"] is not None) == factory.decodes_proposals  # the capability attribute
    assert out["alpha"].shape == (B, K)
    if out["x"] is not None:
        assert out["x"].shape == (B, K, 8) and out["p"].shape == (B, K, 8, 2)
        assert torch.isfinite(out["p"]).all()
    torch.manual_seed(1)
    again = generator(scene, nav, ego, alpha)
    assert torch.equal(again["h"], out["h"])  # same seed, same noise, same proposals
    total = out["h"].square().mean() + (0 if out["x"] is None else out["x"].square().mean())
    for extra in (out.get("diffusion") or {}).values():  # heads that h and x do not reach
        if isinstance(extra, torch.Tensor) and extra.requires_grad:
            total = total + extra.square().mean()
    total.backward()
    grads = [p.grad for p in generator.parameters() if p.requires_grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads)


def test_drift_generator_depends_on_noise_scene_and_alpha() -> None:
    factory = GENERATORS.get("drift")
    torch.manual_seed(0)
    generator = factory(dim=D, pca=_pca().torch_decoder(), **factory.tiny_kwargs())
    scene, nav, ego, alpha = _inputs()
    noise = torch.randn(B, K, D)
    base = generator(scene, nav, ego, alpha, noise)["x"]
    assert not torch.allclose(base[:, 0], base[:, 1])  # different noise, different proposals
    assert not torch.allclose(generator(scene * 2, nav, ego, alpha, noise)["x"], base)
    # adaLN starts as identity; after one step on the α path, α changes the output
    with torch.no_grad():
        for block in generator.blocks:
            block.mixer.norm_tokens.modulation[-1].weight.normal_()
    moved = generator(scene, nav, ego, alpha, noise)["x"]
    assert not torch.allclose(generator(scene, nav, ego, alpha * 0.1, noise)["x"], moved)
    # the decoded positions are the fixed inverse PCA of the coefficients (paper Eq. 2)
    out = generator(scene, nav, ego, alpha, noise)
    pca = _pca()
    expected = pca.decode(out["x"].detach().double().numpy())
    assert np.allclose(out["p"].detach().numpy(), expected, atol=1e-4)


@pytest.mark.parametrize("name", AGGREGATORS.names())
def test_aggregator_contract(name: str) -> None:
    factory = AGGREGATORS.get(name)
    torch.manual_seed(0)
    aggregator = factory(dim=D, group_alphas=(0.5, 0.9), **factory.tiny_kwargs())
    scene, nav, ego, alpha = _inputs()
    h = torch.randn(B, K, D, requires_grad=True)
    proposals = torch.cumsum(torch.rand(B, K, 8, 2), dim=2).requires_grad_(True)
    plan = aggregator(h, alpha, scene, nav, ego, proposals)
    assert plan.shape == (B, 8, 3) and torch.isfinite(plan).all()
    assert (plan[..., 2].abs() <= np.pi).all()
    assert torch.equal(aggregator(h, alpha, scene, nav, ego, proposals), plan)
    plan.square().mean().backward()
    params = list(aggregator.parameters())
    if params:  # learned: every parameter and h get a gradient; proposals are not used
        assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in params)
        assert h.grad is not None and h.grad.abs().sum() > 0
        assert proposals.grad is None
    else:  # mean: the decoded proposals are what it averages
        assert proposals.grad is not None and proposals.grad.abs().sum() > 0


def test_learned_pooling_stays_inside_each_alpha_group() -> None:
    factory = AGGREGATORS.get("learned")
    torch.manual_seed(0)
    aggregator = factory(dim=D, group_alphas=(0.5, 0.9), **factory.tiny_kwargs())
    _, _, _, alpha = _inputs()
    h = torch.randn(B, K, D)
    pooled = aggregator.pooled(h, alpha)
    changed = h.clone()
    changed[:, 4:] += 5.0  # only the α = 0.9 group
    pooled_changed = aggregator.pooled(changed, alpha)
    assert torch.allclose(pooled[:, 0], pooled_changed[:, 0], atol=1e-6)
    assert not torch.allclose(pooled[:, 1], pooled_changed[:, 1])


def test_mean_aggregator_is_the_proposal_mean() -> None:
    proposals = torch.tensor(
        [[[[i + 1.0, 0.0] for i in range(8)], [[i + 1.0, 2.0] for i in range(8)]]]
    )
    plan = AGGREGATORS.create("mean")(None, None, None, None, None, proposals)
    assert torch.allclose(plan[0, :, :2], proposals[0].mean(0))
    assert abs(float(plan[0, 0, 2]) - np.arctan2(1.0, 1.0)) < 1e-6
    assert torch.allclose(plan[0, 1:, 2], torch.zeros(7))


@pytest.mark.parametrize("generator", GENERATORS.names())
@pytest.mark.parametrize("aggregator", AGGREGATORS.names())
def test_planner_assembles_every_pair(generator: str, aggregator: str) -> None:
    if AGGREGATORS.get(aggregator).needs_proposals and not (
        GENERATORS.get(generator).decodes_proposals
    ):
        pytest.skip(f"{aggregator} aggregates decoded proposals; generator {generator} has none")
    cfg = load_config(
        "smoke", [f"model.generator.name={generator}", f"model.aggregator.name={aggregator}"]
    )
    torch.manual_seed(0)
    model = build_model(cfg, _pca())
    batch = {
        "frames": torch.rand(B, 4, 3, 36, 64),
        "command": torch.eye(4)[:B],
        "ego": torch.randn(B, 4),
    }
    alpha = inference_alpha(B, [0.5, 0.9], [3, 2])
    out = model(batch, alpha)
    assert out["trajectory"].shape == (B, 8, 3)
    assert torch.isfinite(out["trajectory"]).all()


@pytest.mark.parametrize("name", LOSSES.names())
def test_loss_contract(name: str) -> None:
    """Every loss: a finite scalar, float logs, and a gradient into what it supervises."""
    torch.manual_seed(0)
    x = torch.randn(B, K, 8, requires_grad=True)
    plan = torch.cumsum(torch.rand(B, 8, 3), dim=1).requires_grad_(True)
    outputs = {"x": x, "alpha": torch.rand(B, K), "trajectory": plan, "h": torch.randn(B, K, D)}
    square = torch.tensor([[-50.0, -50.0, 50.0, -50.0], [50.0, -50.0, 50.0, 50.0],
                           [50.0, 50.0, -50.0, 50.0], [-50.0, 50.0, -50.0, -50.0]])  # fmt: skip
    batch = {
        "expert": torch.cumsum(torch.rand(B, 8, 3), dim=1),
        "expert_latent": torch.randn(B, 8),
        "prior_latent": torch.randn(B, 32, 8),
        "prior_mask": torch.ones(B, 32, dtype=torch.bool),
        "road_segments": square.expand(B, -1, -1),
        "road_kind": torch.ones(B, 4, dtype=torch.int8),
    }
    plan.data[:, :, 0] = torch.linspace(42.0, 49.8, 8)  # inside, the last ones near the edge
    plan.data[:, :, 1] = 0.0
    reg = torch.cumsum(torch.rand(2, B, K, 8, 2), dim=3).requires_grad_(True)  # 2 layers
    outputs["diffusion"] = {"cls": torch.randn(2, B, K, requires_grad=True), "reg": reg,
                            "anchors": torch.cumsum(torch.rand(K, 8, 2), dim=1)}  # fmt: skip
    scene = torch.randn(B, S, D, requires_grad=True)  # the planner's scene tokens
    outputs["scene"] = scene
    from drift.data.bev import BEV_CHANNELS, BevSpec

    spec = BevSpec()  # the bev_semantic target: a multi-hot raster of every channel
    batch["bev"] = (torch.rand(B, len(BEV_CHANNELS), spec.height, spec.width) > 0.7).float()
    kwargs = {"scene_dim": D} if name == "bev_semantic" else {}
    value, logs = LOSSES.create(name, **kwargs)(outputs, batch)
    assert value.ndim == 0 and torch.isfinite(value)
    assert all(isinstance(v, float) for v in logs.values())
    value.backward()
    grad = {"drift": x.grad, "diffusion": reg.grad, "bev_semantic": scene.grad}.get(name, plan.grad)
    assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0
