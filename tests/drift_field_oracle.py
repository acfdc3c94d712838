"""An independent float64 numpy oracle of the latent drift field and loss (issue 12 item 2).

Written from the paper's equations (DRIFT §III-C, Eq. 4 and Eq. latent_drift) and methods.md §1
(Drifting Models' Algorithm 2 §1.2, the official recipe §1.3–1.4, Sinkhorn §1.8, DRIFT's recipe
§1.10), not from components/losses/: one scene at a time, plain loops, padded positives dropped
instead of masked. Shapes as in the code: x (B, K, d), positives (B, P, d), mask (B, P).
"""

from __future__ import annotations

import numpy as np

SELF_MASK = 100.0  # methods.md §1.3 step 4: +100 on the mean-1 distance of the x–x diagonal
FLOOR = 1e-6  # methods.md §1.3 step 5: softmax_row ⊙ softmax_col clamped at 1e-6
LAMBDA_FLOOR = 1e-8  # methods.md §1.3 step 5: λ_τ = sqrt(max(mean(F_τ²), 1e-8))


def distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, d), (M, d) → (N, M) Euclidean distances, sqrt(max(‖a − b‖², 1e-8)) (methods.md §1.3)."""
    return np.sqrt(np.maximum(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1), 1e-8))


def scale(x: np.ndarray, targets: list[tuple[np.ndarray, np.ndarray]]) -> float:
    """One s over the batch: the mean of every x–x distance (diagonal included) and every
    x–valid-target distance (methods.md §1.3 step 2, §1.10 step 1), at least 1e-3."""
    values = []
    for b in range(x.shape[0]):
        values.append(distances(x[b], x[b]).ravel())
        for points, mask in targets:
            values.append(distances(x[b], points[b][mask[b]]).ravel())
    return max(float(np.concatenate(values).mean()), 1e-3)


def _softmax_rows(logits: np.ndarray) -> np.ndarray:
    shifted = np.exp(logits - logits.max(axis=1, keepdims=True))
    return shifted / shifted.sum(axis=1, keepdims=True)


def _lse(logits: np.ndarray, axis: int) -> np.ndarray:
    top = logits.max(axis=axis, keepdims=True)
    return top + np.log(np.exp(logits - top).sum(axis=axis, keepdims=True))


def log_plan(
    d_neg: np.ndarray, d_pos: np.ndarray, tau: float, kernel: str, normalization: str,
    iters: int, self_mask: bool,
) -> np.ndarray:  # fmt: skip
    """log A (K, K + P) over [negatives | positives] for one scene's mean-1 distances.

    Kernel: "rbf" exp(−d²/τ) (paper §III-C), "laplace" exp(−d/τ) (methods.md §0.1). Doubly
    normalized by `iters` log-domain Sinkhorn steps (rows, then columns; methods.md §1.8) or by
    the geometric mean sqrt(max(softmax_row ⊙ softmax_col, 1e-6)) (methods.md §1.2–1.3).
    """
    d = np.concatenate([d_neg, d_pos], axis=1)
    if self_mask:
        d = d.copy()
        d[np.arange(len(d_neg)), np.arange(len(d_neg))] += SELF_MASK
    logits = -(d**2 if kernel == "rbf" else d) / tau
    if normalization == "geometric":
        row = _softmax_rows(logits)
        col = _softmax_rows(logits.T).T
        return 0.5 * np.log(np.maximum(row * col, FLOOR))
    for _ in range(iters):
        logits = logits - _lse(logits, axis=1)
        logits = logits - _lse(logits, axis=0)
    return logits


def field(
    x: np.ndarray, pos: np.ndarray, d_neg: np.ndarray, d_pos: np.ndarray, tau: float,
    kernel: str, normalization: str, iters: int, weighting: str, self_mask: bool,
) -> np.ndarray:  # fmt: skip
    """V_τ (K, d) of one scene: x (K, d) and pos (P, d) normalized coordinates.

    "paper" (Eq. 4): V = Σ_m A⁺_km/Σ_m A⁺_km (y_m − x_k) − Σ_n A⁻_kn/Σ_n A⁻_kn (x_n − x_k).
    "official" (methods.md §1.2 step 4): weights A⁺·rowsum(A⁻) and A⁻·rowsum(A⁺) instead.
    """
    k = len(x)
    log_a = log_plan(d_neg, d_pos, tau, kernel, normalization, iters, self_mask)
    to_pos = pos[None, :, :] - x[:, None, :]  # (K, P, d): y_m − x_k
    to_neg = x[None, :, :] - x[:, None, :]  # (K, K, d): x_n − x_k
    if weighting == "paper":  # ratios of A taken on log A: the same numbers, no underflow
        w_neg = np.exp(log_a[:, :k] - log_a[:, :k].max(1, keepdims=True))
        w_pos = np.exp(log_a[:, k:] - log_a[:, k:].max(1, keepdims=True))
        w_neg, w_pos = w_neg / w_neg.sum(1, keepdims=True), w_pos / w_pos.sum(1, keepdims=True)
    else:
        a = np.exp(log_a)
        a_neg, a_pos = a[:, :k], a[:, k:]
        w_pos = a_pos * a_neg.sum(1, keepdims=True)
        w_neg = a_neg * a_pos.sum(1, keepdims=True)
    return (w_pos[..., None] * to_pos).sum(1) - (w_neg[..., None] * to_neg).sum(1)


def multi_temperature(
    x: np.ndarray, pos: np.ndarray, mask: np.ndarray, s: float, temperatures: list[float],
    kernel: str, normalization: str, iters: int, weighting: str, self_mask: bool,
) -> tuple[np.ndarray, list[float]]:  # fmt: skip
    """Σ_τ V_τ/λ_τ (B, K, d) in normalized coordinates and the raw mean(V_τ²) per τ.

    Coordinates over c = s/√d, distances over s (methods.md §1.3 step 3); λ_τ the RMS of V_τ
    over every scene, proposal and dimension (methods.md §1.3 step 5, §1.4); the sum over τ.
    """
    c = s / np.sqrt(x.shape[-1])
    total = np.zeros_like(x)
    raw = []
    for tau in temperatures:
        v = np.zeros_like(x)
        for b in range(x.shape[0]):
            p = pos[b][mask[b]]
            if len(p) == 0:
                continue
            d_neg, d_pos = distances(x[b], x[b]) / s, distances(x[b], p) / s
            v[b] = field(x[b] / c, p / c, d_neg, d_pos, tau, kernel, normalization, iters,
                         weighting, self_mask)  # fmt: skip
        raw.append(float((v**2).mean()))
        total += v / np.sqrt(max(raw[-1], LAMBDA_FLOOR))
    return total, raw


def drift_loss(
    x: np.ndarray, alpha: np.ndarray, expert: np.ndarray, prior: np.ndarray,
    prior_mask: np.ndarray, temperatures: list[float], kernel: str = "rbf",
    normalization: str = "sinkhorn", iters: int = 20, weighting: str = "paper",
    self_mask: bool = True,
) -> tuple[float, np.ndarray, float]:  # fmt: skip
    """(loss, d loss / d x (B, K, d), s) of the drift loss (paper Eq. latent_drift).

    V_cond has the expert (B, d) as its one positive, V_unc the prior (B, U, d); one scale s
    from both (methods.md §1.10 step 1); V_total = V_unc + α (V_cond − V_unc) per proposal;
    loss = mean(‖x/c − sg(x/c + V_total)‖²) (methods.md §1.10 step 4), whose gradient is
    −2 V_total / c over the number of elements, since sg() stops the target's.
    """
    one = np.ones((x.shape[0], 1), dtype=bool)
    s = scale(x, [(expert[:, None, :], one), (prior, prior_mask)])
    args = (temperatures, kernel, normalization, iters, weighting, self_mask)
    v_cond, _ = multi_temperature(x, expert[:, None, :], one, s, *args)
    v_unc, _ = multi_temperature(x, prior, prior_mask, s, *args)
    v_total = v_unc + alpha[..., None] * (v_cond - v_unc)
    c = s / np.sqrt(x.shape[-1])
    return float((v_total**2).mean()), -2.0 * v_total / c / x.size, s
