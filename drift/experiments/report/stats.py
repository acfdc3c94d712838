"""Intervals over training seeds and scenes together (the tables of drift-report).

A row trained with S seeds has a (S, N) matrix of per-scene scores. Its uncertainty has two
sources: which scenes were drawn and which training runs. The two-stage (hierarchical) percentile
bootstrap resamples both: first S seeds with replacement, then N scenes with replacement, and
averages the chosen cells (Davison & Hinkley 1997, §3.8, "randomly sampled clusters": resample the
clusters, then within them). A Δ between two rows resamples the same seeds and the same scenes
for both, so it is paired at both levels (seed s of one row is paired with seed s of the other:
the same data order and, for rows that share it, the same stage 1).

With one seed this is exactly the scorer's seeded scene bootstrap (``bootstrap_ci``): the same
draws, the same numbers as the single-seed tables.
"""

from __future__ import annotations

import math

import numpy as np

from drift.scoring.evaluate import BOOTSTRAP_SAMPLES, BOOTSTRAP_SEED, bootstrap_ci

CHUNK = 500  # bootstrap samples per block: keeps the (chunk, N) count matrix small


def hierarchical_ci(
    values: np.ndarray, samples: int = BOOTSTRAP_SAMPLES, seed: int = BOOTSTRAP_SEED
) -> tuple[float, float]:
    """Percentile 95% interval of the mean of a (seeds, scenes) matrix, seeds then scenes
    resampled with replacement; one seed row: the scene bootstrap of ``bootstrap_ci``."""
    values = np.asarray(values, dtype=float)
    if values.ndim != 2:
        raise ValueError(f"values must be (seeds, scenes), got shape {values.shape}")
    seeds, scenes = values.shape
    if seeds == 0 or scenes == 0:
        return math.nan, math.nan
    if seeds == 1:
        return bootstrap_ci(values[0], samples, seed)
    rng = np.random.default_rng(seed)
    seed_draws = rng.integers(0, seeds, size=(samples, seeds))
    means = np.empty(samples)
    for start in range(0, samples, CHUNK):
        stop = min(start + CHUNK, samples)
        scene_draws = rng.integers(0, scenes, size=(stop - start, scenes))
        seed_counts = np.stack([np.bincount(d, minlength=seeds) for d in seed_draws[start:stop]])
        scene_counts = np.stack([np.bincount(d, minlength=scenes) for d in scene_draws])
        # Σ_s c_s Σ_j w_j v_sj / (S·N): the mean of the resampled seeds' resampled scenes
        means[start:stop] = np.einsum(
            "bs,sn,bn->b", seed_counts, values, scene_counts, optimize=True
        ) / (seeds * scenes)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def paired_difference(row: np.ndarray, reference: np.ndarray) -> tuple[float, float, float]:
    """Mean of row − reference over (seeds, scenes) and its hierarchical 95% interval; both
    (S, N) with the same seeds and scenes in the same order (see :func:`align_seeds`)."""
    diff = np.asarray(row, float) - np.asarray(reference, float)
    if diff.size == 0:
        return math.nan, math.nan, math.nan
    low, high = hierarchical_ci(diff)
    return float(diff.mean()), low, high


def align_seeds(
    row: dict[int, np.ndarray],
    reference: dict[int, np.ndarray],
    row_fixed: bool = False,
    reference_fixed: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """(S, N) matrices of two rows over the seeds they share. A fixed row (a reference agent,
    scored once, with no training seed) is the same for every seed of the other row."""
    if row_fixed and row:
        only = next(iter(row.values()))
        row = {s: only for s in (reference or row)}
    if reference_fixed and reference:
        only = next(iter(reference.values()))
        reference = {s: only for s in row}
    seeds = sorted(set(row) & set(reference))
    if not seeds:
        return np.empty((0, 0)), np.empty((0, 0))
    return np.stack([row[s] for s in seeds]), np.stack([reference[s] for s in seeds])


def seed_sd(values: np.ndarray) -> float:
    """Standard deviation (ddof 1) over seeds of each seed's scene mean; NaN for one seed."""
    values = np.asarray(values, float)
    if values.shape[0] < 2:
        return math.nan
    return float(np.std(values.mean(axis=1), ddof=1))
