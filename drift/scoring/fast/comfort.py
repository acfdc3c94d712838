"""Batched comfort (v1 C, v2 HC) for the fast scorer, with a certificate of agreement.

Every Savitzky–Golay filter of :mod:`drift.scoring.reference.comfort` (``scipy.signal.savgol_filter``,
mode ``'interp'``) is a fixed linear map of the signal: here it is applied as one matrix product
for all proposals of the batch, the matrix being ``savgol_filter`` of the identity (cached).
Both ways agree to ~1e-15 relative, not bit for bit (scipy's edge fits go through LAPACK
``gelsd``, whose rounding even depends on how many signals are filtered together). NAVSIM rounds
every filtered value to 8 decimals and compares it with strict bounds, so the two can only
disagree when an unrounded value lies within that noise of a bound. :func:`comfort_batch`
therefore also returns the proposals with a value closer to a bound than a safe margin (for the
jerks the margin also covers a flip of the intermediate 8-decimal rounding at every sample), and
the caller recomputes those few exactly as the reference path does.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.signal import savgol_filter

from drift.scoring.constants import AX, AY, DT, HEADING
from drift.scoring.reference.comfort import (
    ACC_POLY,
    DECIMALS,
    JERK_INNER_WINDOW,
    JERK_POLY,
    MAX_ABS_LAT_ACCEL,
    MAX_ABS_LON_JERK,
    MAX_ABS_MAG_JERK,
    MAX_ABS_YAW_ACCEL,
    MAX_ABS_YAW_RATE,
    MAX_LON_ACCEL,
    MIN_LON_ACCEL,
    V2_JERK_WINDOW,
    YAW_ACCEL_POLY,
    YAW_RATE_POLY,
    YAW_WINDOW,
    mean_delta,
    phase_unwrap,
    time_points,
    version_signals,
)

ROUNDING_UNIT = 10.0**-DECIMALS
# assumed bound on |operator − scipy| of one filtered value: absolute plus relative to the
# proposal's largest input magnitude (observed: ~1e-15 relative)
ABSOLUTE_ERROR = 1e-9
RELATIVE_ERROR = 1e-11


@lru_cache(maxsize=64)
def _operator(n: int, window: int, poly: int, deriv: int, delta: float) -> np.ndarray:
    """(n, n) H with savgol_filter(x, ...) ≈ x @ H for (P, n) signals x."""
    window = min(window, n)
    if not poly < window:
        raise ValueError(f"{poly} < {window} does not hold")
    h = savgol_filter(np.eye(n), window, poly, deriv=deriv, delta=delta, axis=-1)
    h.setflags(write=False)
    return h


def _gain(operator: np.ndarray) -> float:
    """max over outputs of Σ |coefficients|: the largest change of an output per unit input."""
    return float(np.abs(operator).sum(axis=0).max())


def _check(
    values: np.ndarray, low: float, high: float, margin: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(P, T) unrounded, margin (P,) -> (pass (P,), uncertain (P,)) for strict bounds on the
    8-decimal values."""
    rounded = np.round(values, DECIMALS)
    ok = np.all((rounded > low) & (rounded < high), axis=-1)
    distance = np.minimum(np.abs(values - low), np.abs(values - high)).min(axis=-1)
    return ok, ~(distance > margin)  # NaN counts as uncertain


def comfort_batch(states: np.ndarray, version: str) -> tuple[np.ndarray, np.ndarray]:
    """states (P, T, 11) -> (comfort (P,) float 0/1, uncertain (P,) bool).

    The pipeline of ``comfort.comfort_flags`` (navsim.md §3.12, §4.3, §4.4) for all proposals at
    once. Where ``uncertain`` is False the value equals ``comfort.comfort``'s."""
    states = np.asarray(states, dtype=np.float64)
    n_proposals, n_time = states.shape[:2]
    if n_proposals == 0:
        return np.zeros(0), np.zeros(0, dtype=bool)
    delta = mean_delta(time_points(n_time, DT))
    ax, ay, acc_window, jerk_window = version_signals(states, version)
    smooth_acc = _operator(n_time, acc_window, ACC_POLY, 0, 1.0)
    smooth_inner = _operator(n_time, JERK_INNER_WINDOW, ACC_POLY, 0, 1.0)
    jerk_op = _operator(n_time, jerk_window, JERK_POLY, 1, delta)
    yaw_accel_op = _operator(n_time, YAW_WINDOW, YAW_ACCEL_POLY, 2, delta)
    yaw_rate_op = _operator(n_time, YAW_WINDOW, YAW_RATE_POLY, 1, delta)

    heading = phase_unwrap(states[..., HEADING])
    magnitude = np.hypot(states[..., AX], states[..., AY])
    scale = np.max(np.abs(np.concatenate([ax, ay, magnitude, heading], axis=-1)), axis=-1)  # (P,)

    def margin(operator: np.ndarray, rounded_input: bool) -> np.ndarray:
        error = ABSOLUTE_ERROR + RELATIVE_ERROR * _gain(operator) * scale
        if rounded_input:  # the jerk filters read 8-decimal values that may round the other way
            error = error + 1.01 * ROUNDING_UNIT * _gain(operator)
        return error + ROUNDING_UNIT  # the final rounding

    def jerk(acc_raw: np.ndarray) -> np.ndarray:
        return np.round(acc_raw @ smooth_inner, DECIMALS) @ jerk_op

    checks = (
        (ax @ smooth_acc, MIN_LON_ACCEL, MAX_LON_ACCEL, margin(smooth_acc, False)),
        (ay @ smooth_acc, -MAX_ABS_LAT_ACCEL, MAX_ABS_LAT_ACCEL, margin(smooth_acc, False)),
        (jerk(magnitude), -MAX_ABS_MAG_JERK, MAX_ABS_MAG_JERK, margin(jerk_op, True)),
        (jerk(ax), -MAX_ABS_LON_JERK, MAX_ABS_LON_JERK, margin(jerk_op, True)),
        (
            heading @ yaw_accel_op,
            -MAX_ABS_YAW_ACCEL,
            MAX_ABS_YAW_ACCEL,
            margin(yaw_accel_op, False),
        ),
        (heading @ yaw_rate_op, -MAX_ABS_YAW_RATE, MAX_ABS_YAW_RATE, margin(yaw_rate_op, False)),
    )
    ok = np.ones(n_proposals, dtype=bool)
    uncertain = np.zeros(n_proposals, dtype=bool)
    for values, low, high, m in checks:
        passed, near = _check(values, low, high, m)
        ok &= passed
        uncertain |= near
    return ok.astype(np.float64), uncertain


def extended_comfort_batch(
    current: np.ndarray, previous: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Two-frame EC (navsim.md §4.5) of N pairs: current, previous (N, T, 11) simulated agent
    states -> (EC (N,) float 0/1, uncertain (N,) bool), as ``comfort.extended_comfort`` per pair.

    Where ``uncertain`` is False the value equals the reference's; the rounded features may
    differ by one 8-decimal unit per sample, which moves an RMS of differences by at most twice
    that, so RMS values that close to a threshold are flagged."""
    from drift.scoring.reference.comfort import (
        EC_ACCEL_THRESHOLD,
        EC_JERK_THRESHOLD,
        EC_OVERLAP_OFFSET,
        EC_YAW_ACCEL_POLY,
        EC_YAW_ACCEL_THRESHOLD,
        EC_YAW_RATE_THRESHOLD,
    )

    current = np.asarray(current, dtype=np.float64)
    previous = np.asarray(previous, dtype=np.float64)
    if current.shape != previous.shape or current.ndim != 3:
        raise ValueError(f"expected two (N, T, 11) arrays, got {current.shape}, {previous.shape}")
    n, n_time = current.shape[:2]
    if n == 0:
        return np.zeros(0), np.zeros(0, dtype=bool)
    n_overlap = n_time - EC_OVERLAP_OFFSET
    delta = mean_delta(time_points(n_overlap, DT))
    smooth = _operator(n_overlap, JERK_INNER_WINDOW, ACC_POLY, 0, 1.0)
    jerk_op = _operator(n_overlap, V2_JERK_WINDOW, JERK_POLY, 1, delta)
    rate_op = _operator(n_overlap, YAW_WINDOW, YAW_RATE_POLY, 1, delta)
    accel_op = _operator(n_overlap, YAW_WINDOW, EC_YAW_ACCEL_POLY, 2, delta)

    def features(states: np.ndarray) -> tuple[np.ndarray, ...]:
        magnitude = np.hypot(states[..., AX], states[..., AY])
        heading = phase_unwrap(states[..., HEADING])
        acc = np.round(magnitude @ smooth, DECIMALS)
        return (
            acc,
            np.round(acc @ jerk_op, DECIMALS),
            np.round(heading @ rate_op, DECIMALS),
            np.round(heading @ accel_op, DECIMALS),
            np.max(np.abs(np.concatenate([magnitude, heading], axis=-1)), axis=-1),
        )

    cur = features(current[:, :n_overlap])
    prev = features(previous[:, EC_OVERLAP_OFFSET:])
    scale = np.maximum(cur[-1], prev[-1])
    thresholds = (
        EC_ACCEL_THRESHOLD,
        EC_JERK_THRESHOLD,
        EC_YAW_RATE_THRESHOLD,
        EC_YAW_ACCEL_THRESHOLD,
    )
    operators = (smooth, jerk_op, rate_op, accel_op)
    ok = np.ones(n, dtype=bool)
    uncertain = np.zeros(n, dtype=bool)
    for i, (threshold, operator) in enumerate(zip(thresholds, operators, strict=True)):
        rms = np.sqrt(np.mean((cur[i] - prev[i]) ** 2, axis=-1))
        per_sample = ROUNDING_UNIT + ABSOLUTE_ERROR + RELATIVE_ERROR * _gain(operator) * scale
        if i == 1:  # the jerk reads the rounded |a|, which may round the other way
            per_sample = per_sample + 1.01 * ROUNDING_UNIT * _gain(jerk_op)
        ok &= rms <= threshold
        uncertain |= ~(np.abs(rms - threshold) > 2.0 * per_sample)
    return ok.astype(np.float64), uncertain
