"""Fits and extrapolation of ``drift-bench scaling``'s measurements (drift/experiments/bench/
scaling.py): per quantity a linear fit y = a + b·n and a power law y = c·n^k, each extrapolated
to NAVSIM's split sizes, and a verdict on the shape of the curve over the measured range.

A power-law exponent k near 1 is linear; below it a fixed cost (the linear fit's intercept a)
still weighs at the measured sizes, so the marginal cost b is what the large sizes pay; above it
the cost per scene grows with n. The prior's selection tests min(pool, max_candidates)
candidates per scene (drift/data/prior/selection.py), so its cost is modelled as
a + b·n·min(n, cap): quadratic below the cap, linear beyond, which no fit over sizes below the
cap could show. Which fit is extrapolated: :func:`choose`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

NAVTEST_SCENES = 12146  # navsim.md §1.7: navtest's token count (drift/config.py paper profile)
NAVTRAIN_SCENES = 103288  # navsim.md §1.7: navtrain's token count
LINEAR_EXPONENT = (0.9, 1.1)  # a power-law exponent in this band reads as linear

# (step, quantity, label, unit, the split size it extrapolates to)
QUANTITIES = (
    ("build_train", "work_s", "build, train split", "s", ("navtrain", NAVTRAIN_SCENES)),
    ("prior", "work_s", "prior sets (drift loss)", "s", ("navtrain", NAVTRAIN_SCENES)),
    ("train", "epoch_s", "training, 1 epoch of each stage", "s", ("navtrain", NAVTRAIN_SCENES)),
    ("build_test", "work_s", "build, curated test split", "s", ("navtest", NAVTEST_SCENES)),
    ("score", "work_s", "fast scorer v1 + v2", "s", ("navtest", NAVTEST_SCENES)),
    ("build_train", "peak_rss_mb", "peak RSS, train build", "MB", ("navtrain", NAVTRAIN_SCENES)),
    ("prior", "peak_rss_mb", "peak RSS, prior", "MB", ("navtrain", NAVTRAIN_SCENES)),
    ("train", "peak_rss_mb", "peak RSS, training", "MB", ("navtrain", NAVTRAIN_SCENES)),
    ("build_test", "peak_rss_mb", "peak RSS, test build", "MB", ("navtest", NAVTEST_SCENES)),
    ("score", "peak_rss_mb", "peak RSS, scoring", "MB", ("navtest", NAVTEST_SCENES)),
)

# why a curve bends, per step: the mechanism in the code (the verdict says whether it shows)
CAUSES = {
    "build_train": "scenes come from whole SUMO simulations (network load and warm-up "
    "data.synth.warmup_s, then data.synth.sim_duration_s of traffic), so a small build pays "
    "for simulations it uses only partly; per scene: simulation steps, rendering, shard writes",
    "prior": "each scene tests min(pool − its ego run, max_candidates = 4096) candidate "
    "experts (drift/data/prior/selection.py): n² below 4,096 scenes, linear above",
    "train": "steps per epoch = ⌊n / batch⌋ (whole batches), each the same work; per epoch a "
    "fixed part: Lightning's epoch start and end, the checkpoint write",
    "build_test": "PDM-Closed and curation run on every candidate, and only a fraction is kept, "
    "so the cost follows the candidates (in whole simulations, as the train build)",
    "score": "per scene the fast scorer's batched kernels; fixed: worker start-up and the maps "
    "each process loads once",
}
MEMORY_CAUSE = (
    "peak RSS is of the largest process: flat where a step streams (the builds write shard by "
    "shard), growing where it holds per-scene arrays (the training set's small arrays and "
    "prior sets, N × 32 × 8 × 2 floats; the scorer's per-chunk batches)"
)
PRIOR_CAP = 4096  # drift/data/prior/selection.py PriorParams.max_candidates


def linear_fit(n: np.ndarray, y: np.ndarray) -> dict[str, float]:
    """Least-squares y = intercept + slope · n."""
    slope, intercept = np.polyfit(np.asarray(n, float), np.asarray(y, float), 1)
    return {"intercept": float(intercept), "slope": float(slope)}


def power_fit(n: np.ndarray, y: np.ndarray) -> dict[str, float]:
    """Least squares of log y = log c + k log n (y > 0)."""
    exponent, log_c = np.polyfit(np.log(np.asarray(n, float)), np.log(np.asarray(y, float)), 1)
    return {"coefficient": float(math.exp(log_c)), "exponent": float(exponent)}


def capped_fit(n: np.ndarray, y: np.ndarray, cap: int = PRIOR_CAP) -> dict[str, float]:
    """Least-squares y = intercept + slope · n · min(n, cap) (the prior's candidate cap)."""
    n = np.asarray(n, float)
    fit = linear_fit(n * np.minimum(n, cap), y)
    return fit | {"cap": cap}


def choose(fits: dict[str, dict], residuals: dict[str, float]) -> str:
    """The fit to extrapolate with. Fixed + per-scene costs are linear, and a power law fitted
    where the fixed part still weighs (exponent < 1) would promise too little at 100× the size;
    so linear, unless the points show growth per scene (exponent above the linear band, with
    half the linear fit's residual); the prior's capped model (its mechanism); memory that did
    not grow: flat."""
    for model in ("capped", "flat"):
        if model in fits:
            return model
    power = fits["power"]["exponent"] > LINEAR_EXPONENT[1]
    if power and residuals["power"] < 0.5 * residuals["linear"]:
        return "power"
    return "linear"


def predict(model: str, fit: dict[str, float], n: float) -> float:
    """The value of a fit at n scenes."""
    if model == "flat":
        return fit["value"]
    if model == "linear":
        return fit["intercept"] + fit["slope"] * n
    if model == "power":
        return fit["coefficient"] * n ** fit["exponent"]
    return fit["intercept"] + fit["slope"] * n * min(n, fit["cap"])


def log_rms_residual(model: str, fit: dict[str, float], n: np.ndarray, y: np.ndarray) -> float:
    """RMS of log(y / fit) over the measured points (inf where the fit is not positive)."""
    values = np.array([predict(model, fit, float(v)) for v in n])
    if (values <= 0).any():
        return math.inf
    return float(np.sqrt(np.mean(np.log(np.asarray(y, float) / values) ** 2)))


def shape(n: np.ndarray, y: np.ndarray, power: dict, linear: dict) -> str:
    """The curve's shape over the measured sizes, in words, from the fits."""
    k = power["exponent"]
    marginal = np.diff(y) / np.diff(n)
    steps = ", ".join(f"{m:.3g}" for m in marginal)
    low, high = LINEAR_EXPONENT
    if low <= k <= high:
        return f"linear (exponent {k:.2f}; marginal cost per scene {steps})"
    if k < low:
        share = linear["intercept"] / y[0] if y[0] > 0 else float("nan")
        return (
            f"sublinear (exponent {k:.2f}): a fixed part ≈ {linear['intercept']:.3g} "
            f"({100 * share:.0f} % of the smallest size) dominates small sizes; marginal cost "
            f"per scene {steps}"
        )
    return f"superlinear (exponent {k:.2f}): the marginal cost per scene grows ({steps})"


def fit_quantity(step: str, points: list[dict], quantity: str) -> dict[str, Any] | None:
    """Fits, extrapolation and shape of one quantity; None with fewer than 3 positive points."""
    pairs = [(p["n"], p[quantity]) for p in points if p.get(quantity) is not None]
    if len(pairs) < 3 or any(v <= 0 for _, v in pairs):
        return None
    n, y = (np.array(v, float) for v in zip(*pairs, strict=True))
    fits = {"linear": linear_fit(n, y), "power": power_fit(n, y)}
    if step == "prior" and quantity == "work_s":
        fits["capped"] = capped_fit(n, y)
    if quantity == "peak_rss_mb" and fits["linear"]["slope"] <= 0:
        fits["flat"] = {"value": float(y.max())}  # no growth measured: the largest value
    residuals = {m: log_rms_residual(m, f, n, y) for m, f in fits.items()}
    preferred = choose(fits, residuals)
    _, _, label, unit, (target, size) = next(
        q for q in QUANTITIES if q[0] == step and q[1] == quantity
    )
    return {
        "step": step,
        "quantity": quantity,
        "label": label,
        "unit": unit,
        "sizes": n.tolist(),
        "values": y.tolist(),
        "fits": fits,
        "log_rms_residual": residuals,
        "preferred": preferred,
        "target": target,
        "target_scenes": size,
        "extrapolated": {m: predict(m, f, size) for m, f in fits.items()},
        "shape": shape(n, y, fits["power"], fits["linear"]),
        "cause": MEMORY_CAUSE if quantity == "peak_rss_mb" else CAUSES[step],
    }


def fit_all(measurements: dict[str, list[dict]]) -> list[dict[str, Any]]:
    """Every quantity of :data:`QUANTITIES` that was measured at 3 or more sizes."""
    out = []
    for step, quantity, *_ in QUANTITIES:
        fitted = fit_quantity(step, measurements.get(step, []), quantity)
        if fitted is not None:
            out.append(fitted)
    return out
