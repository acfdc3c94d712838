"""EP normalisation and the v1 / v2 aggregation, on arrays: the arithmetic both scorer paths call.

The reference path (:mod:`drift.scoring.reference.pdm_score`) calls these on the P proposals of one
scene, the fast path (:mod:`drift.scoring.fast.score`) on the (PDM-Closed, agent) pairs of a whole
batch at once; one definition keeps the two bit-identical (tests/test_scoring_fast.py). The
operation order of each expression is NAVSIM's and must not be rearranged: the score files are
compared byte for byte.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from drift.scoring.keys import (
    DAC,
    EC_WEIGHT,
    NC,
    V1_WEIGHTS,
    V2_FILTERED,
    V2_MULTIPLIERS,
    V2_WEIGHTS,
)

PROGRESS_THRESHOLD_M = 5.0  # navsim.md §3.11 / §4.3: progress_distance_threshold


def ep_v1(masked: np.ndarray, best: np.ndarray | float, multiplier: np.ndarray) -> np.ndarray:
    """navsim.md §3.11 [v1]: progress masked by NC·DAC over the best masked progress ``best``;
    at most 5 m of progress, 1 unless the proposal is masked to 0."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(
            best > PROGRESS_THRESHOLD_M, masked / best, np.where(multiplier == 0, 0.0, 1.0)
        )


def ep_v2(raw: np.ndarray, best: np.ndarray | float) -> np.ndarray:
    """navsim.md §4.3 [v2]: raw (unmasked) progress over the best masked progress, clipped to
    [0, 1]; 1 when the best is at most 5 m."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(best > PROGRESS_THRESHOLD_M, np.clip(raw / best, 0, 1), 1.0)


def v1_score(columns: Mapping[str, np.ndarray]) -> np.ndarray:
    """navsim.md §3.13: PDMS = NC · DAC · weighted mean of EP, TTC, C (and DDC at weight 0)."""
    weighted = sum(w * columns[k] for k, w in V1_WEIGHTS.items()) / sum(V1_WEIGHTS.values())
    return columns[NC] * columns[DAC] * weighted


def v2_multiplier(columns: Mapping[str, np.ndarray]) -> np.ndarray:
    """navsim.md §4.1: NC · DAC · DDC · TLC, multiplied in that order (np.prod over the four)."""
    return np.prod([columns[k] for k in V2_MULTIPLIERS], axis=0)


def v2_proposal_scores(columns: Mapping[str, np.ndarray]) -> np.ndarray:
    """v2 pdm_score of every proposal without EC (HEAD's PDM-Closed ranking, navsim.md §3.14)."""
    weighted = sum(w * columns[k] for k, w in V2_WEIGHTS.items()) / sum(V2_WEIGHTS.values())
    return v2_multiplier(columns) * weighted


def epdms_score(metrics: Mapping[str, float], ec: float) -> float:
    """navsim.md §4.1: EPDMS of one trajectory; a NaN EC drops both value and weight (14)."""
    multiplier = np.prod([metrics[k] for k in V2_MULTIPLIERS])
    weighted = sum(w * metrics[k] for k, w in V2_WEIGHTS.items())
    total = sum(V2_WEIGHTS.values())
    if not math.isnan(ec):
        weighted, total = weighted + EC_WEIGHT * ec, total + EC_WEIGHT
    return float(multiplier * weighted / total)


def human_filter(metrics: dict[str, float], human: Mapping[str, float]) -> None:
    """navsim.md §4.2 (post-fix 359c7f7): every filtered metric the human fails (0) is set to 1
    for the agent, in place."""
    for key in V2_FILTERED:
        if human[key] == 0:
            metrics[key] = 1.0


def multiplicative_prod(metrics: Mapping[str, float]) -> float:
    """``multiplicative_metrics_prod`` of the (filtered) v2 metrics."""
    return float(np.prod([metrics[k] for k in V2_MULTIPLIERS]))
