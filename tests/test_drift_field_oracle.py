"""The drift field and loss against the float64 numpy oracle (tests/drift_field_oracle.py).

Every kernel × normalization × weighting, with and without the self mask, at each temperature;
the multi-temperature sum with its per-τ unit-RMS rescale; the loss value and gradient with the
α mix; the Sinkhorn marginals. The last test checks that the comparison has teeth: each mutant of
the field (kernel, weighting, self mask, temperatures, α, per-τ rescale) departs from the oracle.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import pytest
import torch

import components.losses.drift as drift_module
import components.losses.drift_field as field_module
from components.losses.drift import DriftLoss
from components.losses.drift_field import (
    FieldConfig,
    batch_scale,
    field_at_temperature,
    log_affinity,
    multi_temperature_field,
    pairwise_distance,
)
from tests import drift_field_oracle as oracle

TEMPERATURES = [0.02, 0.05, 0.2]  # methods.md §1.3: Drifting Models' R_list
DEFAULT = DriftLoss().field  # losses.drift's defaults (DriftLossConfig)
VARIANTS = [
    FieldConfig(kernel, normalization, 20, weighting, self_mask)
    for kernel in ("rbf", "laplace")
    for normalization in ("sinkhorn", "geometric")
    for weighting in ("paper", "official")
    for self_mask in (True, False)
]
IDS = [
    f"{c.kernel}-{c.normalization}-{c.weighting}-{'mask' if c.self_mask else 'nomask'}"
    for c in VARIANTS
]


def _inputs(seed: int = 0) -> dict[str, np.ndarray]:
    """3 scenes × 12 proposals in d = 8; 10 positives, of which scene 0 pads 4 and scene 1 pads 7;
    one expert per scene; α per proposal. The proposals sit off their positives, with spreads
    that differ between scenes, so every temperature weighs the targets differently."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(3, 12, 8)) * np.array([1.0, 0.5, 2.0])[:, None, None]
    positives = rng.normal(size=(3, 10, 8)) + 1.5
    mask = np.ones((3, 10), dtype=bool)
    mask[0, 6:], mask[1, 3:] = False, False
    positives[~mask] = 1e3  # padded rows hold garbage: they must not matter
    expert = rng.normal(size=(3, 8)) - 1.0
    alpha = rng.uniform(size=(3, 12))
    return {"x": x, "positives": positives, "mask": mask, "expert": expert, "alpha": alpha}


def _t(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(a)


def _code_field(cfg: FieldConfig, tau: float, data: dict) -> np.ndarray:
    """The code's V_τ (B, K, d) in float64, normalized coordinates."""
    x, pos, mask = _t(data["x"]), _t(data["positives"]), _t(data["mask"])
    s = batch_scale(x, [(pos, mask)])
    c = s / 8**0.5
    dx, dp = pairwise_distance(x, x) / s, pairwise_distance(x, pos) / s
    attraction, repulsion = field_module.field_at_temperature(
        x / c, pos / c, mask, dx, dp, tau, cfg
    )
    return (attraction - repulsion).numpy()


def _oracle_field(cfg: FieldConfig, tau: float, data: dict) -> np.ndarray:
    x, pos, mask = data["x"], data["positives"], data["mask"]
    s = oracle.scale(x, [(pos, mask)])
    c = s / 8**0.5
    out = np.zeros_like(x)
    for b in range(len(x)):
        p = pos[b][mask[b]]
        d_neg, d_pos = oracle.distances(x[b], x[b]) / s, oracle.distances(x[b], p) / s
        out[b] = oracle.field(x[b] / c, p / c, d_neg, d_pos, tau, cfg.kernel, cfg.normalization,
                              cfg.sinkhorn_iters, cfg.weighting, cfg.self_mask)  # fmt: skip
    return out


def _oracle_args(cfg: FieldConfig) -> tuple:
    return (cfg.kernel, cfg.normalization, cfg.sinkhorn_iters, cfg.weighting, cfg.self_mask)


def _code_multi(cfg: FieldConfig, data: dict) -> tuple[np.ndarray, list[float]]:
    x, pos, mask = _t(data["x"]), _t(data["positives"]), _t(data["mask"])
    s = batch_scale(x, [(pos, mask)])
    total, raw = drift_module.multi_temperature_field(x, pos, mask, s, TEMPERATURES, cfg)
    return total.numpy(), [float(r) for r in raw]


def _oracle_multi(cfg: FieldConfig, data: dict) -> tuple[np.ndarray, list[float]]:
    x, pos, mask = data["x"], data["positives"], data["mask"]
    s = oracle.scale(x, [(pos, mask)])
    return oracle.multi_temperature(x, pos, mask, s, TEMPERATURES, *_oracle_args(cfg))


def _code_loss(cfg: FieldConfig, data: dict) -> tuple[float, np.ndarray, float]:
    x = _t(data["x"]).clone().requires_grad_(True)
    batch = {
        "expert_latent": _t(data["expert"]),
        "prior_latent": _t(data["positives"]),
        "prior_mask": _t(data["mask"]),
    }
    loss_fn = DriftLoss(kernel=cfg.kernel, normalization=cfg.normalization,
                        sinkhorn_iters=cfg.sinkhorn_iters, temperatures=list(TEMPERATURES),
                        weighting=cfg.weighting, self_mask=cfg.self_mask)  # fmt: skip
    value, logs = loss_fn({"x": x, "alpha": _t(data["alpha"])}, batch)
    value.backward()
    return float(value.detach()), x.grad.numpy(), logs["drift/scale"]


def _oracle_loss(cfg: FieldConfig, data: dict) -> tuple[float, np.ndarray, float]:
    return oracle.drift_loss(data["x"], data["alpha"], data["expert"], data["positives"],
                             data["mask"], TEMPERATURES, *_oracle_args(cfg))  # fmt: skip


def _close(a: np.ndarray, b: np.ndarray) -> bool:
    return np.allclose(a, b, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("cfg", VARIANTS, ids=IDS)
def test_field_at_each_temperature_matches_oracle(cfg: FieldConfig) -> None:
    data = _inputs()
    for tau in TEMPERATURES:
        np.testing.assert_allclose(
            _code_field(cfg, tau, data), _oracle_field(cfg, tau, data), rtol=1e-7, atol=1e-9
        )


@pytest.mark.parametrize("cfg", VARIANTS, ids=IDS)
def test_multi_temperature_field_matches_oracle(cfg: FieldConfig) -> None:
    data = _inputs(1)
    total, raw = _code_multi(cfg, data)
    expected_total, expected_raw = _oracle_multi(cfg, data)
    np.testing.assert_allclose(raw, expected_raw, rtol=1e-7)
    np.testing.assert_allclose(total, expected_total, rtol=1e-7, atol=1e-9)
    # each per-τ field is rescaled to unit RMS, so their sum has an RMS of at most len(τ)
    assert np.sqrt((total**2).mean()) <= len(TEMPERATURES) + 1e-9


@pytest.mark.parametrize("cfg", VARIANTS, ids=IDS)
def test_loss_and_gradient_match_oracle(cfg: FieldConfig) -> None:
    data = _inputs(2)
    value, grad, s = _code_loss(cfg, data)
    expected_value, expected_grad, expected_s = _oracle_loss(cfg, data)
    assert s == pytest.approx(expected_s, rel=1e-7)
    assert value == pytest.approx(expected_value, rel=1e-7)
    np.testing.assert_allclose(grad, expected_grad, rtol=1e-7, atol=1e-12)


def test_float32_default_loss_matches_oracle() -> None:
    """The training dtype, with the default field (RBF, Sinkhorn, paper weighting) on 32 × 32
    proposals far off their expert, where float32 affinities underflow at τ = 0.02."""
    rng = np.random.default_rng(3)
    expert = rng.normal(size=(32, 8)) * 3.0
    prior = rng.normal(size=(32, 32, 8)) * 3.0
    direction = rng.normal(size=(32, 1, 8))
    direction *= 2.0 * np.sqrt(8) / np.linalg.norm(direction, axis=-1, keepdims=True)
    x = expert[:, None, :] + 1.5 * (direction + rng.normal(size=(32, 32, 8)))  # 2σ off
    data = {"x": x, "expert": expert, "positives": prior, "mask": np.ones((32, 32), dtype=bool),
            "alpha": rng.uniform(size=(32, 32))}  # fmt: skip
    expected_value, expected_grad, _ = _oracle_loss(DEFAULT, data)
    as32 = {k: v.astype(np.float32) if v.dtype == np.float64 else v for k, v in data.items()}
    value, grad, _ = _code_loss(DEFAULT, as32)
    assert value == pytest.approx(expected_value, rel=1e-3)
    scale = np.abs(expected_grad).max()
    np.testing.assert_allclose(grad, expected_grad, rtol=0, atol=1e-3 * scale)


def _sinkhorn_plans(kernel: str, tau: float, iters: int) -> tuple[torch.Tensor, ...]:
    """(plan (B, K, K + P), valid columns (B, K + P), d_xx, d_xp) of the self-masked field."""
    data = _inputs(4)
    x, pos, mask = _t(data["x"]), _t(data["positives"]), _t(data["mask"])
    s = batch_scale(x, [(pos, mask)])
    dx, dp = pairwise_distance(x, x) / s, pairwise_distance(x, pos) / s
    d = torch.cat([dx + 100.0 * torch.eye(12, dtype=dx.dtype), dp], -1)
    columns = torch.cat([torch.ones(3, 12, dtype=torch.bool), mask], -1)
    cfg = FieldConfig(kernel, "sinkhorn", iters, "paper", True)
    plan = log_affinity(-(d.square() if kernel == "rbf" else d) / tau, columns, cfg).exp()
    return plan, columns, dx, dp


@pytest.mark.parametrize("kernel", ["rbf", "laplace"])
@pytest.mark.parametrize("tau", TEMPERATURES)
def test_sinkhorn_plan_matches_oracle_and_its_marginals(kernel: str, tau: float) -> None:
    """The default 20 iterations give the oracle's plan; the column step comes last
    (methods.md §1.8), so every valid column sums to 1, and padded columns get no mass. The rows,
    whose marginal cannot also be 1 (K rows against K + P columns), converge to equal sums
    (K + P)/K: after 1000 iterations. (After 20 they are still up to 33 % off at τ = 0.02.)"""
    plan, columns, dx, dp = _sinkhorn_plans(kernel, tau, 20)
    for b in range(3):
        valid = columns[b].numpy()
        p = dp[b][:, valid[12:]].numpy()
        expected = np.exp(oracle.log_plan(dx[b].numpy(), p, tau, kernel, "sinkhorn", 20, True))
        np.testing.assert_allclose(plan[b][:, valid].numpy(), expected, rtol=1e-7, atol=1e-12)
        assert bool((plan[b][:, ~valid] == 0.0).all())
        np.testing.assert_allclose(plan[b][:, valid].sum(0).numpy(), 1.0, atol=1e-12)
    plan, columns, _, _ = _sinkhorn_plans(kernel, tau, 1000)
    np.testing.assert_allclose(plan.sum(1)[columns].numpy(), 1.0, atol=1e-12)
    rows = columns.sum(-1, keepdim=True).to(plan.dtype) / 12
    np.testing.assert_allclose(plan.sum(-1).numpy(), rows.expand(-1, 12).numpy(), rtol=1e-5)


# ---- the comparison has teeth: each mutant departs from the oracle ------------------------------
def _swap(**change: object) -> Callable:
    """field_at_temperature with one FieldConfig choice replaced (kernel, weighting, self mask)."""

    def mutant(*args):  # noqa: ANN002, ANN202
        cfg = args[-1]
        flipped = {key: (value(cfg) if callable(value) else value) for key, value in change.items()}
        return field_at_temperature(*args[:-1], dataclasses.replace(cfg, **flipped))

    return mutant


def _first_temperature_only(x, p, m, s, temperatures, cfg):  # noqa: ANN001, ANN202
    """The field of the first τ alone instead of the sum (the raw values of all still logged)."""
    total, _ = multi_temperature_field(x, p, m, s, temperatures[:1], cfg)
    return total, multi_temperature_field(x, p, m, s, temperatures, cfg)[1]


MUTANTS = {
    "rbf_laplace_swapped": (
        field_module, "field_at_temperature",
        _swap(kernel=lambda c: "laplace" if c.kernel == "rbf" else "rbf"),
    ),
    "paper_official_swapped": (
        field_module, "field_at_temperature",
        _swap(weighting=lambda c: "official" if c.weighting == "paper" else "paper"),
    ),
    "no_self_mask": (field_module, "field_at_temperature", _swap(self_mask=False)),
    "one_temperature": (drift_module, "multi_temperature_field", _first_temperature_only),
    "no_unit_rms_rescale": (field_module, "unit_rms", lambda v: v),
}  # fmt: skip


@pytest.mark.parametrize("name", sorted(MUTANTS) + ["reversed_alpha"])
@pytest.mark.parametrize(
    "cfg", [DEFAULT, FieldConfig("laplace", "geometric", 20, "official", True)], ids=["rbf", "lap"]
)
def test_each_mutant_departs_from_the_oracle(
    name: str, cfg: FieldConfig, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A dropped stop-gradient cannot be monkeypatched in: the loss's gradient is compared
    with the oracle's −2 V_total / c / n in test_loss_and_gradient_match_oracle, which a target
    without sg() (gradient 0) fails."""
    data = _inputs(2)
    _, expected_grad, _ = _oracle_loss(cfg, data)
    assert _close(_code_loss(cfg, data)[1], expected_grad)  # the unmutated code agrees
    if name == "reversed_alpha":  # V_unc + (1 − α)(V_cond − V_unc): the code given 1 − α
        data = {**data, "alpha": 1.0 - data["alpha"]}
    else:
        module, attribute, mutant = MUTANTS[name]
        monkeypatch.setattr(module, attribute, mutant)
    assert not _close(_code_loss(cfg, data)[1], expected_grad)
