"""NAVSIM comfort metrics: v1 comfort (C), v2 history comfort (HC) and v2 extended comfort (EC).

A re-implementation of NAVSIM's ``pdm_comfort_metrics.py`` (v1.1 and HEAD), of
``PDMScorer._calculate_history_comfort`` and of the two-frame EC of ``scene_aggregator.py``,
following ``navsim.md`` §3.12, §4.3, §4.4, §4.5 and §7 items 7, 8 and 11.

All filtering goes through ``scipy.signal.savgol_filter`` itself (default mode ``'interp'``; the
even window 8 included), vectorised over proposals along the last (time) axis.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import savgol_filter

from drift.data.geometry import principal_value
from drift.scoring.constants import (
    ANGULAR_ACCELERATION,
    ANGULAR_VELOCITY,
    AX,
    AY,
    DT,
    HEADING,
    REAR_AXLE_TO_CENTER,
    STATE_SIZE,
    STEERING_RATE,
)

# --- comfort bounds, all strict (min < x < max) at every sample -------------------------------
MIN_LON_ACCEL = -4.05  # navsim.md §3.12: lon. accel lower bound [m/s²]
MAX_LON_ACCEL = 2.40  # navsim.md §3.12: lon. accel upper bound [m/s²]
MAX_ABS_LAT_ACCEL = 4.89  # navsim.md §3.12: |lat. accel| bound [m/s²]
MAX_ABS_MAG_JERK = 8.37  # navsim.md §3.12: |jerk magnitude| bound [m/s³]
MAX_ABS_LON_JERK = 4.13  # navsim.md §3.12: |lon. jerk| bound [m/s³]
MAX_ABS_YAW_RATE = 0.95  # navsim.md §3.12: |yaw rate| bound [rad/s]
MAX_ABS_YAW_ACCEL = 1.93  # navsim.md §3.12: |yaw accel| bound [rad/s²]

# --- Savitzky–Golay settings -------------------------------------------------------------------
DECIMALS = 8  # navsim.md §3.12: every filtered value is rounded to 8 decimals
ACC_POLY = 2  # navsim.md §3.12: savgol(·, 2) for the accelerations
JERK_INNER_WINDOW = 8  # navsim.md §3.12: jerk smooths the acceleration with savgol(8, 2) first
JERK_POLY = 2  # navsim.md §3.12: jerk derivative poly 2
YAW_WINDOW = 5  # navsim.md §3.12: yaw filters always use window 5 (window_length not forwarded)
YAW_RATE_POLY = 2  # navsim.md §3.12: yaw rate = derivative 1, poly 2
YAW_ACCEL_POLY = 3  # navsim.md §3.12: yaw accel = derivative 2, poly 3
# navsim.md §3.12 / §7 item 7: v1 windows 41/41/8→41 are NAVSIM's ``window_length=n_time`` on the
# 41 simulated states, i.e. the whole horizon; None stands for "n_time".
V1_ACC_WINDOW: int | None = None  # navsim.md §3.12 [v1]: lon/lat accel window 41 (= n_time)
V1_JERK_WINDOW: int | None = None  # navsim.md §3.12 [v1]: jerk derivative window 41 (= n_time)
V2_ACC_WINDOW = 8  # navsim.md §3.12, §4.3 [v2]: lon/lat accel window 8
V2_JERK_WINDOW = 15  # navsim.md §3.12, §4.3 [v2]: jerk derivative window 15

# --- history comfort ---------------------------------------------------------------------------
HISTORY_INTERVAL_US = 100_000  # navsim.md §4.4: the past is sampled every 0.1 s (µs timestamps)
NUM_HISTORY_STATES = 14  # navsim.md §4.4: 15 samples −1.5…−0.1 s, last dropped → 14

# --- two-frame extended comfort ----------------------------------------------------------------
EC_ACCEL_THRESHOLD = 0.7  # navsim.md §4.5: rms Δ|a| ≤ 0.7 m/s² (inclusive)
EC_JERK_THRESHOLD = 0.5  # navsim.md §4.5: rms Δjerk ≤ 0.5 m/s³ (inclusive)
EC_YAW_RATE_THRESHOLD = 0.1  # navsim.md §4.5: rms Δyaw rate ≤ 0.1 rad/s (inclusive)
EC_YAW_ACCEL_THRESHOLD = 0.1  # navsim.md §4.5: rms Δyaw accel ≤ 0.1 rad/s² (inclusive)
EC_FRAME_INTERVAL_S = 0.5  # navsim.md §4.5: the predecessor is planned 0.5 s earlier
EC_OVERLAP_OFFSET = 5  # navsim.md §4.5: round(0.5 / 0.1) = 5
EC_YAW_ACCEL_POLY = 2  # navsim.md §4.5: EC yaw accel = derivative 2 with poly **2**

FLAG_NAMES = ("lon_acceleration", "lat_acceleration", "jerk", "lon_jerk", "yaw_accel", "yaw_rate")
_TWO_PI = 2.0 * np.pi


# --- signal helpers ----------------------------------------------------------------------------
def time_points(n: int, dt: float) -> np.ndarray:
    """(n,) time stamps ``arange(n) · dt`` as NAVSIM builds them (navsim.md §3.12, §4.4)."""
    return np.arange(0, n).astype(np.float64) * dt


def mean_delta(time_points_s: np.ndarray) -> float:
    """Mean Δt of the time stamps: the ``delta`` NAVSIM passes to derivatives (navsim.md §3.12)."""
    dx = np.diff(time_points_s)
    if not (dx > 0).all():
        raise RuntimeError("time points are not strictly increasing")
    return float(dx.mean())


def _smooth(signal: np.ndarray, window: int, poly: int) -> np.ndarray:
    """(P, T) -> (P, T): savgol(min(window, T), poly) along time, rounded to 8 decimals."""
    n = signal.shape[-1]
    out = savgol_filter(signal, window_length=min(window, n), polyorder=poly, axis=-1)
    return np.round(out, DECIMALS)


def _derivative(signal: np.ndarray, delta: float, window: int, poly: int, deriv: int) -> np.ndarray:
    """(P, T) -> (P, T): savgol derivative ``deriv`` (not rounded; callers round)."""
    window = min(window, signal.shape[-1])
    if not poly < window:
        raise ValueError(f"{poly} < {window} does not hold")
    return savgol_filter(
        signal, window_length=window, polyorder=poly, deriv=deriv, delta=delta, axis=-1
    )


def phase_unwrap(headings: np.ndarray) -> np.ndarray:
    """(..., T) -> (..., T): NAVSIM's cumulative 2π·round(Δθ/2π) unwrap (navsim.md §3.12)."""
    adjustments = np.zeros_like(headings)
    adjustments[..., 1:] = np.cumsum(np.round(np.diff(headings, axis=-1) / _TWO_PI), axis=-1)
    return headings - _TWO_PI * adjustments


def center_acceleration(states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P, T, 11) -> centre-shifted (ax, ay), each (P, T) (navsim.md §4.4).

    a_c = a_rear + d·ω² + d·α component-wise with d = (1.461, 0): only ax changes."""
    omega = states[..., ANGULAR_VELOCITY]
    alpha = states[..., ANGULAR_ACCELERATION]
    ax = states[..., AX] + REAR_AXLE_TO_CENTER * omega**2 + REAR_AXLE_TO_CENTER * alpha
    ay = states[..., AY].copy()  # d_y = 0
    return ax, ay


def _yaw_rate(states: np.ndarray, delta: float) -> np.ndarray:
    """(P, T, 11) -> (P, T) yaw rate: derivative 1 of the unwrapped heading, savgol(5, 2)."""
    heading = phase_unwrap(states[..., HEADING])
    return np.round(_derivative(heading, delta, YAW_WINDOW, YAW_RATE_POLY, 1), DECIMALS)


def _yaw_accel(states: np.ndarray, delta: float, poly: int) -> np.ndarray:
    """(P, T, 11) -> (P, T) yaw acceleration: derivative 2 of the unwrapped heading, window 5."""
    heading = phase_unwrap(states[..., HEADING])
    return np.round(_derivative(heading, delta, YAW_WINDOW, poly, 2), DECIMALS)


def _jerk(acc_raw: np.ndarray, delta: float, window: int) -> np.ndarray:
    """(P, T) raw acceleration -> (P, T) jerk: savgol(8, 2), round, derivative 1, round."""
    acc = _smooth(acc_raw, JERK_INNER_WINDOW, ACC_POLY)
    return np.round(_derivative(acc, delta, window, JERK_POLY, 1), DECIMALS)


def _within(metric: np.ndarray, low: float, high: float) -> np.ndarray:
    """(P, T) -> (P,): strict low < x < high at every sample (navsim.md §3.12)."""
    return np.all((metric > low) & (metric < high), axis=-1)


def _as_batch(states: np.ndarray) -> np.ndarray:
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 3 or states.shape[-1] != STATE_SIZE:
        raise ValueError(f"expected states of shape (P, T, {STATE_SIZE}), got {states.shape}")
    return states


# --- public API ----------------------------------------------------------------------------------
def version_signals(states: np.ndarray, version: str) -> tuple[np.ndarray, np.ndarray, int, int]:
    """(ax, ay, acceleration window, jerk window) of a comfort version: v1 rear-axle ax / ay and
    windows n_time / n_time; v2 centre-shifted ax (navsim.md §4.4) and windows 8 / 15."""
    n_time = states.shape[1]
    if version == "v1":
        acc_window = n_time if V1_ACC_WINDOW is None else V1_ACC_WINDOW
        jerk_window = n_time if V1_JERK_WINDOW is None else V1_JERK_WINDOW
        return states[..., AX], states[..., AY], acc_window, jerk_window
    if version == "v2":
        ax, ay = center_acceleration(states)
        return ax, ay, V2_ACC_WINDOW, V2_JERK_WINDOW
    raise ValueError(f"unknown comfort version {version!r} (expected 'v1' or 'v2')")


def comfort_flags(states: np.ndarray, version: str = "v1", dt: float = DT) -> dict[str, np.ndarray]:
    """The six ``ego_is_comfortable`` sub-flags per proposal (navsim.md §3.12, §4.3, §4.4).

    states (P, T, 11) -> {"lon_acceleration", "lat_acceleration", "jerk", "lon_jerk", "yaw_accel",
    "yaw_rate"}: (P,) bool, each True when the bound holds strictly at all T samples.
    v1: rear-axle ax/ay, windows 41/41/8→41/5/5 (41 = n_time); v2: centre-shifted ax (navsim.md
    §4.4), windows 8/8/8→15/5/5. Time stamps are arange(T)·dt; derivatives use delta = mean Δt.
    """
    states = _as_batch(states)
    n_time = states.shape[1]
    delta = mean_delta(time_points(n_time, dt))
    ax, ay, acc_window, jerk_window = version_signals(states, version)

    lon_acc = _smooth(ax, acc_window, ACC_POLY)
    lat_acc = _smooth(ay, acc_window, ACC_POLY)
    # navsim.md §4.4: the jerk magnitude keeps the rear-axle hypot(ax, ay) in both versions
    magnitude = np.hypot(states[..., AX], states[..., AY])
    jerk = _jerk(magnitude, delta, jerk_window)
    lon_jerk = _jerk(ax, delta, jerk_window)
    return {
        "lon_acceleration": _within(lon_acc, MIN_LON_ACCEL, MAX_LON_ACCEL),
        "lat_acceleration": _within(lat_acc, -MAX_ABS_LAT_ACCEL, MAX_ABS_LAT_ACCEL),
        "jerk": _within(jerk, -MAX_ABS_MAG_JERK, MAX_ABS_MAG_JERK),
        "lon_jerk": _within(lon_jerk, -MAX_ABS_LON_JERK, MAX_ABS_LON_JERK),
        "yaw_accel": _within(
            _yaw_accel(states, delta, YAW_ACCEL_POLY), -MAX_ABS_YAW_ACCEL, MAX_ABS_YAW_ACCEL
        ),
        "yaw_rate": _within(_yaw_rate(states, delta), -MAX_ABS_YAW_RATE, MAX_ABS_YAW_RATE),
    }


def comfort(states: np.ndarray, version: str = "v1") -> np.ndarray:
    """states (P, T, 11) -> (P,) float 0/1: 1 iff all six comfort flags hold (navsim.md §3.12)."""
    flags = comfort_flags(states, version)
    return np.logical_and.reduce([flags[name] for name in FLAG_NAMES]).astype(np.float64)


def interpolate_linear(
    times_us: np.ndarray, states: np.ndarray, sample_times_us: np.ndarray
) -> np.ndarray:
    """nuPlan ``InterpolatedTrajectory`` sampling (navsim.md §3.2): (N,), (N, 11), (M,) -> (M, 11).

    Linear in time over x, y, vx, vy, ax, ay and steering angle (scipy ``interp1d`` formula);
    heading linear after ``np.unwrap`` and wrapped back. Steering rate, ω and α, which nuPlan
    loses (0), are interpolated here too: ``history_states`` zeroes them."""
    x = np.asarray(times_us, dtype=np.float64)
    x_new = np.asarray(sample_times_us, dtype=np.float64)
    if np.any(x_new < x[0]) or np.any(x_new > x[-1]):
        raise ValueError("sample times outside the trajectory's time range")
    y = np.array(states, dtype=np.float64, copy=True)
    y[:, HEADING] = np.unwrap(y[:, HEADING])
    hi = np.clip(np.searchsorted(x, x_new, side="left"), 1, len(x) - 1)
    lo = hi - 1
    slope = (y[hi] - y[lo]) / (x[hi] - x[lo])[:, None]
    out = slope * (x_new - x[lo])[:, None] + y[lo]
    out[:, HEADING] = principal_value(out[:, HEADING])
    return out


def history_states(past_times_us: np.ndarray, past_states: np.ndarray) -> np.ndarray:
    """The 14 history states of HC (navsim.md §4.4).

    Interpolates the past human trajectory (4 ego states at −1.5…0 s: times (4,) int µs, states
    (4, 11) in constants.py column order) at arange(start, end, 0.1 s) µs and drops the last
    element -> (14, 11), i.e. −1.5…−0.2 s. Steering rate, ω and α come out 0 (nuPlan's
    interpolation drops them), so the centre shift leaves the history's ax unchanged.
    """
    times = np.asarray(past_times_us, dtype=np.int64)
    past = np.asarray(past_states, dtype=np.float64)
    sample_times = np.arange(times[0], times[-1], HISTORY_INTERVAL_US, dtype=np.int64)
    try:
        from drift.scoring.reference.simulation import interpolate_states
    except ImportError:
        interpolate_states = interpolate_linear
    out = np.asarray(interpolate_states(times, past, sample_times), dtype=np.float64)[:-1].copy()
    out[:, [STEERING_RATE, ANGULAR_VELOCITY, ANGULAR_ACCELERATION]] = 0.0
    return out


def history_comfort(history: np.ndarray | None, simulated: np.ndarray) -> np.ndarray:
    """HC per proposal (navsim.md §4.4): (P,) float 0/1.

    v2 comfort over concatenate(history (14, 11) broadcast to each proposal, simulated
    (P, 41, 11)) = (P, 55, 11), timed uniformly at 0.1 s (the hidden 0.2 s gap between −0.2 s and
    0 s is treated as 0.1 s). 1 for every proposal when history is None.
    """
    simulated = _as_batch(simulated)
    n_proposals = simulated.shape[0]
    if history is None:
        return np.ones(n_proposals, dtype=np.float64)
    history = np.asarray(history, dtype=np.float64)
    past = np.broadcast_to(history[None], (n_proposals, *history.shape))
    return comfort(np.concatenate([past, simulated], axis=1), "v2")


def _ec_features(states: np.ndarray, delta: float) -> tuple[np.ndarray, ...]:
    """(P, T, 11) -> (|a|, jerk, yaw rate, yaw accel), each (P, T) (navsim.md §4.5)."""
    magnitude = np.hypot(states[..., AX], states[..., AY])
    return (
        _smooth(magnitude, JERK_INNER_WINDOW, ACC_POLY),
        _jerk(magnitude, delta, V2_JERK_WINDOW),
        _yaw_rate(states, delta),
        _yaw_accel(states, delta, EC_YAW_ACCEL_POLY),
    )


def extended_comfort(current: np.ndarray, previous: np.ndarray) -> float:
    """EC ∈ {0, 1} (navsim.md §4.5, §7 item 11).

    current, previous: (41, 11) simulated agent states of this token and of its predecessor
    planned 0.5 s earlier. Compares current[0:36] with previous[5:41] (36 states at 0.1 s): the
    RMS over time of the per-sample feature difference must satisfy rms |a| ≤ 0.7, jerk ≤ 0.5,
    yaw rate ≤ 0.1 and yaw accel ≤ 0.1 (inclusive).
    """
    current = np.asarray(current, dtype=np.float64)
    previous = np.asarray(previous, dtype=np.float64)
    if current.shape != previous.shape or current.ndim != 2:
        raise ValueError(f"expected two (T, 11) arrays, got {current.shape}, {previous.shape}")
    n_overlap = current.shape[0] - EC_OVERLAP_OFFSET
    cur = current[None, :n_overlap]
    prev = previous[None, EC_OVERLAP_OFFSET:]
    delta = mean_delta(time_points(n_overlap, DT))
    thresholds = (
        EC_ACCEL_THRESHOLD,
        EC_JERK_THRESHOLD,
        EC_YAW_RATE_THRESHOLD,
        EC_YAW_ACCEL_THRESHOLD,
    )
    ok = True
    for f_cur, f_prev, threshold in zip(
        _ec_features(cur, delta), _ec_features(prev, delta), thresholds, strict=True
    ):
        rms = np.sqrt(np.mean((f_cur - f_prev) ** 2, axis=-1))
        ok = ok and bool(rms[0] <= threshold)
    return float(ok)


__all__ = [
    "FLAG_NAMES",
    "center_acceleration",
    "comfort",
    "comfort_flags",
    "extended_comfort",
    "history_comfort",
    "history_states",
    "phase_unwrap",
]
