"""The drifting field in the PCA latent (paper §III-C; methods.md §1.2–1.10).

A field attracts every generated sample x_k towards affinity-weighted positives and repels it from
the other generated samples (the negatives). Everything here is computed under no_grad: the loss
only uses the field as a stop-gradient target (methods.md §1.1).

Shapes: x (B, K, d) generated latents of B scenes; positives (B, P, d) with a mask (B, P).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

KERNELS = ("rbf", "laplace")
NORMALIZATIONS = ("sinkhorn", "geometric")
WEIGHTINGS = ("paper", "official")
SELF_MASK_DISTANCE = 100.0  # methods.md §1.3: +100 on the mean-1 distance of the x–x diagonal
MASKED_LOGIT = -1.0e9  # padded positives: no affinity, finite so log-domain sums stay NaN-free
AFFINITY_FLOOR = 1.0e-6  # methods.md §1.3: the official clamp of softmax_row ⊙ softmax_col


@dataclass(frozen=True)
class FieldConfig:
    """Kernel, normalization and weighting of one field: the values (and their defaults, with
    their sources) are DriftLossConfig's (components/losses/drift.py)."""

    kernel: str
    normalization: str
    sinkhorn_iters: int
    weighting: str
    self_mask: bool

    def __post_init__(self) -> None:
        for value, valid, what in (
            (self.kernel, KERNELS, "kernel"),
            (self.normalization, NORMALIZATIONS, "normalization"),
            (self.weighting, WEIGHTINGS, "weighting"),
        ):
            if value not in valid:
                raise ValueError(f"drift field {what}={value!r}; valid: {', '.join(valid)}")


def pairwise_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, N, d), (B, M, d) → (B, N, M) Euclidean distances (methods.md §1.3: clamped at 1e-8)."""
    squared = (
        (a * a).sum(-1)[..., :, None] + (b * b).sum(-1)[..., None, :] - 2 * a @ b.transpose(1, 2)
    )
    return squared.clamp_min(1e-8).sqrt()


def batch_scale(x: torch.Tensor, targets: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
    """One scalar s over the whole batch: the mean distance of x to every target set, the x–x
    block included (methods.md §1.3 step 2). targets: (points (B, P, d), mask (B, P)) pairs."""
    total = pairwise_distance(x, x).sum()
    count = torch.tensor(float(x.shape[0] * x.shape[1] ** 2), device=x.device)
    for points, mask in targets:
        weight = mask[:, None, :].to(x.dtype)
        total = total + (pairwise_distance(x, points) * weight).sum()
        count = count + weight.sum() * x.shape[1]
    return (total / count).clamp_min(1e-3)


def _masked(logits: torch.Tensor, column_mask: torch.Tensor) -> torch.Tensor:
    return torch.where(column_mask[:, None, :], logits, torch.full_like(logits, MASKED_LOGIT))


def log_affinity(logits: torch.Tensor, column_mask: torch.Tensor, cfg: FieldConfig) -> torch.Tensor:
    """log A of the doubly normalized affinities of a (B, K, M) logit matrix over
    [negatives | positives]; padded columns hold MASKED_LOGIT (A = 0).

    Kept in the log domain: at τ = 0.02 a proposal's every affinity to a far positive set is
    below float32's smallest number, and only the log keeps their ratios (issue 12 D).
    """
    logits = _masked(logits, column_mask)
    if cfg.normalization == "geometric":  # methods.md §1.2 step 3 and §1.3 step 5
        log_rc = torch.log_softmax(logits, dim=-1) + torch.log_softmax(logits, dim=-2)
        return _masked(0.5 * log_rc.clamp_min(math.log(AFFINITY_FLOOR)), column_mask)
    padded = ~column_mask[:, None, :]
    for _ in range(cfg.sinkhorn_iters):  # methods.md §1.8: alternating row and column steps
        # in place on the masked copy: the same numbers as logits - lse, without a new tensor
        logits.sub_(torch.logsumexp(logits, dim=-1, keepdim=True))
        logits.sub_(torch.logsumexp(logits, dim=-2, keepdim=True))
        # padded columns would be made uniform by the column step: keep them out
        logits.masked_fill_(padded, MASKED_LOGIT)
    return logits


def centroid_weights(
    log_a: torch.Tensor, column_mask: torch.Tensor, k: int, cfg: FieldConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """(w_neg (B, K, K), w_pos (B, K, P)): the weights of the negative and positive targets.

    "paper" (§III-C, Eq. 4): A⁺_km / Σ_m A⁺_km and A⁻_kn / Σ_n A⁻_kn, each row summing to 1,
    computed as a softmax over log A so that no proposal loses its attraction to underflow
    (dividing exponentials that are all 0 in float32 gave weights summing to ≈ 0, issue 12 D).
    A scene without any positive gets w_pos = 0. "official": the cross-weighting of Drifting
    Models' Algorithm 2 (methods.md §1.2 step 4), row sums of w_pos and w_neg equal.
    """
    mask = column_mask[:, None, :].to(log_a.dtype)
    if cfg.weighting == "paper":
        w_neg = torch.softmax(log_a[..., :k], dim=-1)
        w_pos = torch.softmax(log_a[..., k:], dim=-1) * mask[..., k:]
        return w_neg, w_pos
    affinity = log_a.exp() * mask
    a_neg, a_pos = affinity[..., :k], affinity[..., k:]
    return a_neg * a_pos.sum(-1, keepdim=True), a_pos * a_neg.sum(-1, keepdim=True)


def field_at_temperature(
    x: torch.Tensor,
    positives: torch.Tensor,
    positive_mask: torch.Tensor,
    distance_x: torch.Tensor,
    distance_pos: torch.Tensor,
    temperature: float | Sequence[float],
    cfg: FieldConfig,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(attraction, repulsion), each (B, K, d); the field is attraction − repulsion. Given a
    sequence of T temperatures, each is (T, B, K, d): one field per τ, stacked in front.

    x and positives are in normalized coordinates; distances are the matching mean-1 distances
    (B, K, K) and (B, K, P). With the paper's weighting (§III-C) the attraction is the
    displacement to the affinity-weighted positive centroid and the repulsion the displacement to
    the negative centroid; "official" cross-weights them as Drifting Models' Algorithm 2.

    Several temperatures share one Sinkhorn pass over (T·B, K, K + P): every row and column
    step reduces within one scene's matrix, so the numbers are bit for bit those of one call
    per τ (tests/test_drift_field_batched.py), in a third of the kernel launches at 3 τ.
    """
    k = x.shape[1]
    energy = kernel_energy(distance_x, distance_pos, cfg)
    column_mask = columns(positive_mask, k)
    if isinstance(temperature, (int, float)):
        log_a = log_affinity(-energy / temperature, column_mask, cfg)
        return centroid_field(x, positives, log_a, column_mask, cfg)
    logits = torch.cat([-energy / tau for tau in temperature])  # (T·B, K, K + P)
    log_a = log_affinity(logits, column_mask.repeat(len(temperature), 1), cfg)
    fields = [centroid_field(x, positives, part, column_mask, cfg) for part in
              log_a.split(x.shape[0])]  # fmt: skip
    return torch.stack([a for a, _ in fields]), torch.stack([r for _, r in fields])


def kernel_energy(
    distance_x: torch.Tensor, distance_pos: torch.Tensor, cfg: FieldConfig
) -> torch.Tensor:
    """(B, K, K + P) the kernel's energy over [negatives | positives], before the division by
    τ: d² (rbf) or d (laplace), the x–x diagonal self-masked (methods.md §1.3)."""
    k = distance_x.shape[1]
    distances = torch.cat([distance_x, distance_pos], dim=-1)  # (B, K, K + P)
    if cfg.self_mask:
        eye = torch.eye(k, dtype=torch.bool, device=distances.device)
        diagonal = torch.zeros_like(distances)
        diagonal[..., :k] = eye * SELF_MASK_DISTANCE
        distances = distances + diagonal
    return distances.square() if cfg.kernel == "rbf" else distances


def columns(positive_mask: torch.Tensor, k: int) -> torch.Tensor:
    """(B, K + P) the column mask over [negatives | positives]: every negative is real."""
    return torch.cat([torch.ones_like(positive_mask[:, :1]).expand(-1, k), positive_mask], 1)


def centroid_field(
    x: torch.Tensor, positives: torch.Tensor, log_a: torch.Tensor, column_mask: torch.Tensor,
    cfg: FieldConfig,
) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """(attraction, repulsion), each (B, K, d), from log A (B, K, K + P)."""
    w_neg, w_pos = centroid_weights(log_a, column_mask, x.shape[1], cfg)
    attraction = w_pos @ positives - w_pos.sum(-1, keepdim=True) * x
    repulsion = w_neg @ x - w_neg.sum(-1, keepdim=True) * x
    return attraction, repulsion


def unit_rms(v: torch.Tensor) -> torch.Tensor:
    """V_τ / λ_τ, λ_τ = sqrt(max(mean(V_τ²), 1e-8)) over every scene, proposal and dimension
    (methods.md §1.3 step 5, §1.4)."""
    return v / v.square().mean().clamp_min(1e-8).sqrt()


def multi_temperature_field(
    x: torch.Tensor,
    positives: torch.Tensor,
    positive_mask: torch.Tensor,
    scale: torch.Tensor,
    temperatures: list[float],
    cfg: FieldConfig,
) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Σ_τ V_τ / λ_τ (B, K, d) in normalized coordinates, and the raw mean(V_τ²) per τ.

    methods.md §1.3–1.4: coordinates are divided by c = s/√d (mean distance ≈ √d), distances by s
    (mean ≈ 1), and each per-τ field is rescaled to unit RMS over the batch before summing. A scene
    whose positive set is empty contributes a zero field.
    """
    dim = x.shape[-1]
    c = scale / dim**0.5
    xn, pn = x / c, positives / c
    distance_x = pairwise_distance(x, x) / scale
    distance_pos = pairwise_distance(x, positives) / scale
    has_positive = positive_mask.any(-1)[:, None, None].to(x.dtype)
    attractions, repulsions = field_at_temperature(
        xn, pn, positive_mask, distance_x, distance_pos, tuple(temperatures), cfg
    )
    total = torch.zeros_like(xn)
    raw: list[torch.Tensor] = []
    for attraction, repulsion in zip(attractions, repulsions, strict=True):
        v = (attraction - repulsion) * has_positive
        raw.append(v.square().mean())
        total = total + unit_rms(v)
    return total, raw
