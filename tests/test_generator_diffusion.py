"""The `diffusion` generator (DiffusionDrive-style truncated diffusion, methods.md §2) and its
loss: schedule, truncated noising, the 2-call inference with its DDIM step, the nearest-anchor
loss, K-means anchors, and a tiny train → predict run."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from components.generators.diffusion import (
    DiffusionGenerator,
    add_noise,
    alphas_cumprod,
    denormalize,
    normalize,
)
from components.losses.diffusion import DiffusionLoss, nearest_anchor, sigmoid_focal_loss
from drift.config import load_config
from drift.data.cache import SceneCache
from drift.data.predictions import load_predictions
from drift.errors import ConfigError, DriftError
from drift.model.build import build_model
from drift.model.pca import TrajectoryPCA, expert_positions
from drift.model.planner import inference_alpha
from drift.train.module import stage_weights

B, K, S, D = 2, 6, 10, 16
TIMES = torch.arange(1, 9, dtype=torch.float32) * 0.5  # the 8 waypoints' times, s


def _pca() -> TrajectoryPCA:
    rng = np.random.default_rng(0)
    return TrajectoryPCA.fit(np.cumsum(rng.normal(1.0, 0.3, (64, 8, 2)), axis=1))


def _anchors(k: int = K) -> torch.Tensor:
    """(k, 8, 2): constant speeds 2 … 14 m/s, alternately straight and curving left."""
    speeds = torch.linspace(2.0, 14.0, k)
    bend = torch.tensor([0.0, 0.4] * k)[:k]
    return torch.stack([speeds[:, None] * TIMES, bend[:, None] * TIMES**2], dim=-1)


def _generator(**changes) -> DiffusionGenerator:
    torch.manual_seed(0)
    slots = (0.5,) * 4 + (0.9,) * 2  # as the planner passes the inference set's α per slot
    args = {"anchors": _anchors(), "anchors_count": K, "heads": 2, "slot_alphas": slots} | changes
    return DiffusionGenerator(D, _pca().torch_decoder(), **args)


def _inputs() -> tuple[torch.Tensor, ...]:
    torch.manual_seed(1)
    return torch.randn(B, S, D), torch.randn(B, D), torch.randn(B, D)


def test_schedule_is_diffusers_scaled_linear() -> None:
    cumprod = alphas_cumprod()
    betas = np.linspace(1e-4**0.5, 0.02**0.5, 1000) ** 2  # methods.md §2.2, float64
    assert cumprod.shape == (1000,)
    assert np.allclose(cumprod.numpy(), np.cumprod(1.0 - betas), rtol=2e-4)
    assert (cumprod[1:] < cumprod[:-1]).all()  # monotone decreasing
    assert abs(float(cumprod[0]) - (1.0 - 1e-4)) < 1e-6  # t = 0 is almost clean
    assert float(cumprod[49]) > 0.99 and float(cumprod[-1]) < 0.01


def test_normalization_box() -> None:
    corners = torch.tensor([[-1.2, -20.0], [55.7, 26.0]])  # methods.md §2.1
    assert torch.allclose(normalize(corners), torch.tensor([[-1.0, -1.0], [1.0, 1.0]]))
    points = torch.randn(5, 8, 2) * 10
    assert torch.allclose(denormalize(normalize(points)), points, atol=1e-5)


def test_truncated_noise_stays_near_the_anchors() -> None:
    generator = _generator().train()
    scene, nav, ego = _inputs()
    out = generator(scene, nav, ego, torch.rand(B, 32))  # the training α count is not used
    assert out["h"].shape == (B, K, D) and out["p"].shape == (B, K, 8, 2)
    assert np.allclose(out["alpha"][0], [0.5] * 4 + [0.9] * 2) and out["x"].shape == (B, K, 8)
    steps = out["diffusion"]["timesteps"]
    assert ((steps >= 0) & (steps < 50)).all()
    near = (out["diffusion"]["points"] - _anchors()).norm(dim=-1).mean()
    # the worst truncated step (t = 49) against the full schedule's end (t = 999)
    torch.manual_seed(2)
    noise = torch.randn(64, K, 8, 2)
    x0 = normalize(_anchors()).expand(64, -1, -1, -1)
    cumprod = alphas_cumprod()

    def error(t: int) -> float:
        noisy = add_noise(x0, noise, torch.full((64,), t), cumprod).clamp(-1.0, 1.0)
        return float((denormalize(noisy) - _anchors()).norm(dim=-1).mean())

    assert float(near) < 4.0 and error(49) < 4.0
    assert error(999) > 4 * error(49)


def test_inference_is_two_decoder_calls_with_a_ddim_step_between() -> None:
    generator = _generator().eval()
    scene, nav, ego = _inputs()
    calls = []
    generator.decoder.register_forward_hook(
        lambda module, args, output: calls.append((args[0], args[1], output[2][-1]))
    )
    torch.manual_seed(3)
    noise = torch.randn(B, K, 16)
    alpha = torch.full((B, K), 0.5)
    with torch.no_grad():
        out = generator(scene, nav, ego, alpha, noise)
    assert len(calls) == 2
    (points1, t1, reg1), (points2, t2, reg2) = calls
    assert t1.tolist() == [10] * B and t2.tolist() == [0] * B
    # independently: the anchors noised at t = 8, then DDIM (η = 0, x₀-prediction) 10 → 9
    cumprod = alphas_cumprod().double()
    a8, a9, a10 = cumprod[8], cumprod[9], cumprod[10]
    x8 = a8.sqrt() * normalize(_anchors().double()) + (1 - a8).sqrt() * noise.double().reshape(
        B, K, 8, 2
    )
    assert torch.allclose(points1.double(), denormalize(x8.clamp(-1, 1)), atol=1e-4)
    x0 = normalize(reg1.double()).clamp(-1, 1)
    epsilon = (x8 - a10.sqrt() * x0) / (1 - a10).sqrt()
    x9 = a9.sqrt() * x0 + (1 - a9).sqrt() * epsilon
    assert torch.allclose(points2.double(), denormalize(x9.clamp(-1, 1)), atol=1e-3)
    assert torch.equal(out["p"], reg2)  # the proposals are call 2's regression
    best = out["p"][torch.arange(B), out["diffusion"]["cls"][-1].argmax(-1)]
    assert torch.equal(out["best"], best)
    assert out["diffusion"]["cls"].shape == (2, B, K)  # 2 cascade layers
    with torch.no_grad():
        assert torch.equal(generator(scene, nav, ego, alpha, noise)["p"], out["p"])
        other = generator(scene, nav, ego, alpha, torch.randn(B, K, 16))["p"]
    assert not torch.allclose(other, out["p"])
    calls.clear()
    generator.train()
    generator(scene, nav, ego, alpha)
    assert len(calls) == 1  # training: one decoder call at a random truncated step


def test_anchor_count_mismatch_is_one_clear_error() -> None:
    with pytest.raises(ValueError, match="set model.alpha_groups.counts to sum to 6"):
        _generator(slot_alphas=(0.5,) * 4)
    generator = _generator().eval()
    scene, nav, ego = _inputs()
    with pytest.raises(ValueError, match="set model.inference.counts to sum to 6"):
        generator(scene, nav, ego, torch.rand(B, 4))
    cfg = load_config(
        "smoke", ["model.generator.name=diffusion", "model.alpha_groups.counts=[16,8]"]
    )
    with pytest.raises(ConfigError, match="sum to 48"):
        build_model(cfg, _pca())


def test_default_config_plans_with_48_anchors() -> None:
    cfg = load_config("smoke", ["model.generator.name=diffusion"])
    torch.manual_seed(0)
    model = build_model(cfg, _pca()).eval()
    batch = {"frames": torch.rand(B, 4, 3, 36, 64), "command": torch.eye(4)[:B],
             "ego": torch.randn(B, 4)}  # fmt: skip
    with torch.no_grad():
        out = model(batch, inference_alpha(B, [0.5, 0.9], [32, 16]))
    assert out["p"].shape == (B, 48, 8, 2) and out["trajectory"].shape == (B, 8, 3)
    assert np.allclose(out["alpha"][0], [0.5] * 32 + [0.9] * 16)  # anchor i: the α of slot i


def test_diffusion_loss_takes_the_drift_loss_place() -> None:
    cfg = load_config("smoke", ["model.generator.name=diffusion"])
    assert stage_weights(cfg, 1) == {"diffusion": 1.0}
    assert stage_weights(cfg, 2) == {"trajectory": 1.0, "diffusion": 0.1, "road": 0.2}
    assert stage_weights(load_config("smoke"), 1) == {"drift": 1.0}
    assert stage_weights(load_config("smoke", ["model.generator.name=none"]), 1) == {}
    off = ["model.generator.name=diffusion", "losses.diffusion.enabled=false"]
    assert stage_weights(load_config("smoke", off), 1) == {}


def test_sigmoid_focal_loss_by_hand() -> None:
    logits = torch.tensor([[0.0, 2.0, -1.0]])
    targets = torch.tensor([[1.0, 0.0, 0.0]])

    def sigmoid(z: float) -> float:
        return 1.0 / (1.0 + math.exp(-z))

    # α_t (1 − p_t)^γ · (−log p_t), γ = 2, α = 0.25; p_t = p for the positive, 1 − p otherwise
    terms = [0.25 * (1 - sigmoid(0.0)) ** 2 * -math.log(sigmoid(0.0))]
    terms += [0.75 * sigmoid(z) ** 2 * -math.log(1 - sigmoid(z)) for z in (2.0, -1.0)]
    expected = sum(terms) / 3
    assert abs(expected - 0.43262) < 1e-4  # 0.043322 + 1.237554 + 0.016993, over 3
    assert abs(float(sigmoid_focal_loss(logits, targets)) - expected) < 1e-6


def test_loss_supervises_the_nearest_anchor_mode() -> None:
    anchors = torch.stack([
        torch.stack([TIMES * 2, torch.zeros(8)], -1),  # straight, slow
        torch.stack([TIMES * 6, torch.zeros(8)], -1),  # straight, fast
        torch.stack([TIMES * 4, TIMES**2], -1),  # turning left
    ])  # fmt: skip
    expert = anchors[1] + torch.tensor([0.0, 0.3])
    distance = np.linalg.norm(expert.numpy()[None] - anchors.numpy(), axis=-1).mean(-1)
    assert int(np.argmin(distance)) == 1
    assert nearest_anchor(expert[None], anchors).tolist() == [1]
    cls = torch.zeros(2, 1, 3, requires_grad=True)
    reg = (anchors + 0.5).expand(2, 1, -1, -1, -1).clone().requires_grad_(True)
    batch = {"expert": torch.cat([expert, torch.zeros(8, 1)], dim=-1)[None]}
    value, logs = DiffusionLoss()(
        {"diffusion": {"cls": cls, "reg": reg, "anchors": anchors}}, batch
    )
    # per layer: 10 · mean focal of zero logits (one positive, two negatives) + 8 · L1 (0.5, 0.2)
    focal = (0.25 + 2 * 0.75) * 0.25 * math.log(2.0) / 3
    assert abs(float(value.detach()) - 2 * (10 * focal + 8 * 0.35)) < 1e-5
    assert logs["target_hit"] in (0.0, 1.0) and all(isinstance(v, float) for v in logs.values())
    value.backward()
    assert torch.isfinite(reg.grad).all() and torch.isfinite(cls.grad).all()
    assert reg.grad[:, :, 1].abs().sum() > 0  # only the nearest anchor's mode is regressed
    assert reg.grad[:, :, 0].abs().sum() == 0 and reg.grad[:, :, 2].abs().sum() == 0
    assert cls.grad[:, :, 1].lt(0).all() and cls.grad[:, :, [0, 2]].gt(0).all()


def test_kmeans_anchors_recover_clusters() -> None:
    from drift.model.anchors import fit_anchors

    rng = np.random.default_rng(0)
    centres = _anchors(3).numpy()
    positions = np.concatenate([c + rng.normal(0, 0.1, (40, 8, 2)) for c in centres])
    anchors = fit_anchors(positions, 3, seed=0)
    assert anchors.shape == (3, 8, 2) and anchors.dtype == np.float32
    gaps = np.linalg.norm(anchors[:, None] - centres[None], axis=-1).mean(-1)  # (fit, true)
    assert sorted(gaps.argmin(axis=1).tolist()) == [0, 1, 2] and gaps.min(axis=1).max() < 0.1
    assert np.array_equal(fit_anchors(positions, 3, seed=0), anchors)  # seeded
    with pytest.raises(DriftError, match="at least 5 distinct"):
        fit_anchors(positions[:4], 5, seed=0)


def test_train_and_predict_diffusion(drt_cache: SceneCache, tmp_path: Path) -> None:
    from drift.experiments.predict import predict_checkpoint
    from drift.model.anchors import fit_anchors, load_anchors
    from drift.train.run import train

    cfg = load_config("smoke", [
        "train.batch_size=8", "train.limit_train_batches=2", "model.generator.name=diffusion",
        "model.generator.args.diffusion.anchors_count=8", "model.inference.counts=[4,4]",
        "model.alpha_groups.counts=[4,4]",
    ])  # fmt: skip
    run = tmp_path / "run"
    train(cfg, run, drt_cache.root, progress=False)
    anchors = load_anchors(run / "anchors.npz")
    assert anchors.shape == (8, 8, 2)
    experts = expert_positions(drt_cache)
    assert np.array_equal(anchors, fit_anchors(experts, 8, int(cfg.seed)))
    state = torch.load(run / "checkpoints" / "model.pt", weights_only=True)
    assert np.array_equal(state["generator.anchors"].numpy(), anchors)
    # K-means: the anchors fit the experts better than 8 of the experts themselves do
    flat = experts.reshape(len(experts), -1)

    def distortion(centres: np.ndarray) -> float:
        gaps = np.linalg.norm(flat[:, None] - centres.reshape(len(centres), -1)[None], axis=-1)
        return float(gaps.min(axis=1).mean())

    assert distortion(anchors) < distortion(flat[:: max(len(flat) // 8, 1)][:8])
    header = (run / "metrics.csv").read_text().splitlines()[0]
    assert "train/diffusion" in header and "train/drift" not in header
    for name in ("p0.npz", "p0_again.npz"):
        predict_checkpoint(run, drt_cache.root, run / name, seed=0, progress=False)
    first, again = load_predictions(run / "p0.npz"), load_predictions(run / "p0_again.npz")
    assert first["proposals"].shape == (len(drt_cache), 8, 8, 2)
    assert list(first["proposal_alpha"]) == [0.5] * 4 + [0.9] * 4
    assert np.array_equal(first["poses"], again["poses"])
    assert np.array_equal(first["proposals"], again["proposals"])
    predict_checkpoint(run, drt_cache.root, run / "p1.npz", seed=1, progress=False)
    assert not np.array_equal(load_predictions(run / "p1.npz")["proposals"], first["proposals"])
    with pytest.raises(ValueError, match="sum to 8"):
        predict_checkpoint(
            run, drt_cache.root, run / "bad.npz", overrides=["model.inference.counts=[4,2]"],
            progress=False,
        )  # fmt: skip
