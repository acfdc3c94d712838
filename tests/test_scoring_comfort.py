"""NAVSIM comfort metrics (C, HC, EC) against official NAVSIM outputs and hand-built cases.

Golden data: tests/data/golden/golden_v{1,2}.json (see shared/oracle/README.md §5), made with
NAVSIM's own v1.1 / HEAD scorer. Spec: navsim.md §3.12, §4.3–§4.5, §7 items 7, 8, 11.
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drift.scoring.constants import (
    ANGULAR_ACCELERATION,
    ANGULAR_VELOCITY,
    AX,
    AY,
    HEADING,
    REAR_AXLE_TO_CENTER,
    STATE_SIZE,
    STEERING_ANGLE,
    STEERING_RATE,
    VX,
    VY,
    X,
    Y,
)
from drift.scoring.reference.comfort import (
    EC_OVERLAP_OFFSET,
    FLAG_NAMES,
    NUM_HISTORY_STATES,
    comfort,
    comfort_flags,
    extended_comfort,
    history_comfort,
    history_states,
)

GOLDEN = Path(__file__).parent / "data" / "golden"
T41 = 41


@cache
def golden(version: str) -> dict[str, Any]:
    with open(GOLDEN / f"golden_{version}.json") as f:
        return json.load(f)


def cases(version: str) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    return [(scene, case) for scene in golden(version)["scenes"] for case in scene["cases"]]


def case_ids(version: str) -> list[str]:
    return [f"{scene['name']}/{case['name']}" for scene, case in cases(version)]


def past_to_states(past: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    """metric_cache.past_human_trajectory -> times (4,) int µs, states (4, 11)."""
    times = np.array([entry["time_us"] for entry in past], dtype=np.int64)
    states = np.zeros((len(past), STATE_SIZE))
    for i, entry in enumerate(past):
        states[i, [X, Y, HEADING]] = entry["rear_axle"]
        states[i, [VX, VY]] = entry["rear_axle_velocity_2d"]
        states[i, [AX, AY]] = entry["rear_axle_acceleration_2d"]
        states[i, STEERING_ANGLE] = entry["tire_steering_angle"]
        states[i, STEERING_RATE] = entry["tire_steering_rate"]
        states[i, ANGULAR_VELOCITY] = entry["angular_velocity"]
        states[i, ANGULAR_ACCELERATION] = entry["angular_acceleration"]
    return times, states


def scene_history(scene: dict[str, Any], key: str = "metric_cache") -> np.ndarray:
    return history_states(*past_to_states(scene[key]["past_human_trajectory"]))


def flags_of(states: np.ndarray, version: str) -> dict[str, bool]:
    return {name: bool(value[0]) for name, value in comfort_flags(states[None], version).items()}


# --- golden v1: C and its six flags ---------------------------------------------------------------
@pytest.mark.parametrize(("scene", "case"), cases("v1"), ids=case_ids("v1"))
def test_v1_comfort_matches_official(scene: dict[str, Any], case: dict[str, Any]) -> None:
    pred = np.asarray(case["pred_simulated_states"])
    pdm = np.asarray(scene["pdm_simulated_states"])
    assert flags_of(pred, "v1") == case["details"]["comfort_flags_pred"]
    assert flags_of(pdm, "v1") == case["details"]["comfort_flags_pdm"]
    assert comfort(pred[None], "v1")[0] == case["official"]["comfort"]
    assert comfort(pdm[None], "v1")[0] == case["details"]["pdm"]["comfort"]


def test_v1_vectorized_over_proposals() -> None:
    states = np.stack([np.asarray(case["pred_simulated_states"]) for _, case in cases("v1")])
    expected = np.array([case["official"]["comfort"] for _, case in cases("v1")])
    assert np.array_equal(comfort(states, "v1"), expected)
    assert 0 < expected.sum() < len(expected)  # the golden set holds both outcomes


# --- golden v2: HC and EC -------------------------------------------------------------------------
@pytest.mark.parametrize(("scene", "case"), cases("v2"), ids=case_ids("v2"))
def test_v2_history_comfort_matches_official(scene: dict[str, Any], case: dict[str, Any]) -> None:
    history = scene_history(scene)
    assert history.shape == (NUM_HISTORY_STATES, STATE_SIZE)
    hc = history_comfort(history, np.asarray(case["pred_simulated_states"])[None])
    assert hc.shape == (1,)
    assert hc[0] == case["official"]["history_comfort"]
    assert hc[0] == case["without_human_penalty_filter"]["history_comfort"]
    # the predecessor frame: its own past (−2.0…−0.5 s) and its own simulated states
    hc_prev = history_comfort(
        scene_history(scene, "metric_cache_prev"),
        np.asarray(case["pred_simulated_states_prev"])[None],
    )
    assert hc_prev[0] == case["official_prev_frame"]["history_comfort"]


@pytest.mark.parametrize(("scene", "case"), cases("v2"), ids=case_ids("v2"))
def test_v2_extended_comfort_matches_official(scene: dict[str, Any], case: dict[str, Any]) -> None:
    ec = extended_comfort(
        np.asarray(case["pred_simulated_states"]), np.asarray(case["pred_simulated_states_prev"])
    )
    assert isinstance(ec, float)
    assert ec == case["official"]["two_frame_extended_comfort"]


def test_v2_golden_outcomes_are_mixed() -> None:
    hc = [case["official"]["history_comfort"] for _, case in cases("v2")]
    ec = [case["official"]["two_frame_extended_comfort"] for _, case in cases("v2")]
    assert 0 < sum(hc) < len(hc) and 0 < sum(ec) < len(ec)


def test_v2_history_comfort_vectorized_and_history_matters() -> None:
    for scene in golden("v2")["scenes"]:
        sims = np.stack([np.asarray(case["pred_simulated_states"]) for case in scene["cases"]])
        expected = np.array([case["official"]["history_comfort"] for case in scene["cases"]])
        assert np.array_equal(history_comfort(scene_history(scene), sims), expected)
    # HC is not plain v2 comfort on the 41 simulated states: the history changes the outcome
    sims = np.stack([np.asarray(case["pred_simulated_states"]) for _, case in cases("v2")])
    expected = np.array([case["official"]["history_comfort"] for _, case in cases("v2")])
    assert not np.array_equal(comfort(sims, "v2"), expected)


# --- hand-built states ----------------------------------------------------------------------------
def straight(n: int = T41, speed: float = 10.0, dt: float = 0.1) -> np.ndarray:
    """(n, 11) states driving along +x at constant speed."""
    states = np.zeros((n, STATE_SIZE))
    states[:, X] = speed * np.arange(n) * dt
    states[:, VX] = speed
    return states


def with_column(column: int, values: np.ndarray | float, n: int = T41) -> np.ndarray:
    states = straight(n)
    states[:, column] = values
    return states


BOUND_CASES = [
    # (flag, column, inside value, outside value)
    ("lon_acceleration", AX, 2.39, 2.41),
    ("lon_acceleration", AX, -4.04, -4.06),
    ("lat_acceleration", AY, 4.88, 4.90),
    ("lat_acceleration", AY, -4.88, -4.90),
]


@pytest.mark.parametrize("version", ["v1", "v2"])
@pytest.mark.parametrize(("flag", "column", "inside", "outside"), BOUND_CASES)
def test_constant_acceleration_bounds(
    version: str, flag: str, column: int, inside: float, outside: float
) -> None:
    assert flags_of(with_column(column, inside), version)[flag]
    assert comfort(with_column(column, inside)[None], version)[0] == 1.0
    assert not flags_of(with_column(column, outside), version)[flag]
    assert comfort(with_column(column, outside)[None], version)[0] == 0.0


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_bounds_are_strict(version: str) -> None:
    """A value exactly on the bound fails: savgol output is rounded to 8 decimals first."""
    assert not flags_of(with_column(AX, 2.40), version)["lon_acceleration"]
    assert not flags_of(with_column(AX, -4.05), version)["lon_acceleration"]
    assert not flags_of(with_column(AY, 4.89), version)["lat_acceleration"]
    heading = 0.95 * np.arange(T41) * 0.1
    assert not flags_of(with_column(HEADING, heading), version)["yaw_rate"]


def ramp(n: int, start: float, slope: float, dt: float = 0.1) -> np.ndarray:
    return start + slope * np.arange(n) * dt


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_jerk_magnitude_bound(version: str) -> None:
    """Lateral ramp over 5 samples (0.4 s): |a| rises linearly, lon. jerk stays 0."""
    for slope, ok in [(8.36, True), (8.38, False)]:
        flags = flags_of(with_column(AY, ramp(5, 0.1, slope), n=5), version)
        assert flags["jerk"] is ok
        assert flags["lon_jerk"] and flags["lat_acceleration"]


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_lon_jerk_bound(version: str) -> None:
    """Longitudinal ramp over 6 samples (0.5 s; v2 then uses the even window 6)."""
    for slope, ok in [(4.12, True), (4.14, False)]:
        flags = flags_of(with_column(AX, ramp(6, 0.2, slope), n=6), version)
        assert flags["lon_jerk"] is ok
        assert flags["jerk"] and flags["lon_acceleration"]


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_yaw_rate_bound(version: str) -> None:
    heading = np.arange(T41) * 0.1
    assert flags_of(with_column(HEADING, 0.94 * heading), version)["yaw_rate"]
    assert not flags_of(with_column(HEADING, 0.96 * heading), version)["yaw_rate"]
    assert not flags_of(with_column(HEADING, -0.96 * heading), version)["yaw_rate"]


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_yaw_rate_across_the_pi_wrap(version: str) -> None:
    """Heading crossing ±π (wrapped) is phase-unwrapped before differentiation."""
    raw = 3.0 + 0.94 * np.arange(T41) * 0.1
    wrapped = (raw + np.pi) % (2 * np.pi) - np.pi
    assert np.any(np.abs(np.diff(wrapped)) > np.pi)
    flags = flags_of(with_column(HEADING, wrapped), version)
    assert flags["yaw_rate"] and flags["yaw_accel"]


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_yaw_accel_bound(version: str) -> None:
    t = np.arange(T41) * 0.1
    assert flags_of(with_column(HEADING, 0.5 * 1.92 * t**2), version)["yaw_accel"]
    assert not flags_of(with_column(HEADING, 0.5 * 1.94 * t**2), version)["yaw_accel"]


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_yaw_filters_use_window_5(version: str) -> None:
    """A 0.5 s heading ramp at 1.2 rad/s: window 5 sees 1.2 rad/s (fails); 15 or 41 would not."""
    t = np.arange(T41) * 0.1
    heading = np.clip((t - 1.5) * 1.2, 0.0, 0.6)
    assert not flags_of(with_column(HEADING, heading), version)["yaw_rate"]
    assert flags_of(with_column(HEADING, heading * 0.75), version)["yaw_rate"]


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_yaw_accel_uses_poly_3(version: str) -> None:
    """Heading c·max(0, 0.2 − t)²: the interp-mode edge fit gives |α| = 3c with poly 3 (c with
    poly 2), so c = 1 fails and c = 0.6 passes."""
    t = np.arange(T41) * 0.1
    kink = np.maximum(0.0, 0.2 - t) ** 2
    assert not flags_of(with_column(HEADING, 1.0 * kink), version)["yaw_accel"]
    assert flags_of(with_column(HEADING, 0.6 * kink), version)["yaw_accel"]


def test_v1_and_v2_windows_differ() -> None:
    """A 0.5 s pulse of 3 m/s²: v1's whole-horizon window smooths it away, v2's window 8 not."""
    states = straight()
    states[18:23, AX] = 3.0
    assert all(flags_of(states, "v1").values())
    v2 = flags_of(states, "v2")
    assert not v2["lon_acceleration"]
    assert all(v for name, v in v2.items() if name != "lon_acceleration")


def test_v2_uses_centre_shifted_ax() -> None:
    """Steady turn at ω = 0.6 rad/s, rear ax = 2.0: centre ax = 2.0 + 1.461·0.36 = 2.53 > 2.40."""
    omega = 0.6
    states = with_column(HEADING, omega * np.arange(T41) * 0.1)
    states[:, AX] = 2.0
    states[:, ANGULAR_VELOCITY] = omega
    assert 2.0 + REAR_AXLE_TO_CENTER * omega**2 > 2.40
    assert flags_of(states, "v1")["lon_acceleration"]
    assert not flags_of(states, "v2")["lon_acceleration"]
    # the angular acceleration term shifts ax the same way
    states[:, ANGULAR_VELOCITY] = 0.0
    states[:, ANGULAR_ACCELERATION] = 0.3
    assert not flags_of(states, "v2")["lon_acceleration"]
    states[:, ANGULAR_ACCELERATION] = 0.2
    assert flags_of(states, "v2")["lon_acceleration"]


def test_v2_jerk_magnitude_uses_rear_axle() -> None:
    """Rear ax ramps at 8.38 m/s³ while α cancels it at the centre: only the jerk flag fails."""
    ax = ramp(T41, 0.1, 8.38)
    states = with_column(AX, ax)
    states[:, ANGULAR_ACCELERATION] = (1.0 - ax) / REAR_AXLE_TO_CENTER  # centre ax ≡ 1.0
    flags = flags_of(states, "v2")
    assert not flags["jerk"]
    assert all(v for name, v in flags.items() if name != "jerk")


def test_comfort_shapes_and_errors() -> None:
    states = np.stack([straight(), with_column(AX, 3.0), straight()])
    assert np.array_equal(comfort(states, "v1"), [1.0, 0.0, 1.0])
    assert comfort(states, "v2").dtype == np.float64
    assert tuple(comfort_flags(states, "v2")) == FLAG_NAMES
    for value in comfort_flags(states, "v2").values():
        assert value.shape == (3,) and value.dtype == np.bool_
    with pytest.raises(ValueError):
        comfort(states, "v3")
    with pytest.raises(ValueError):
        comfort(straight())


# --- hand-built HC ----------------------------------------------------------------------------------
def past_human(ax: float = 0.0, heading0: float = 0.0, yaw_rate: float = 0.0):
    """4 ego states at −1.5, −1.0, −0.5, 0 s (times µs, (4, 11)) at 10 m/s along the heading."""
    t = np.array([-1.5, -1.0, -0.5, 0.0])
    times = (1_630_000_000_000_000 + np.round((t + 1.5) * 1e6)).astype(np.int64)
    states = np.zeros((4, STATE_SIZE))
    states[:, X] = 10.0 * t
    heading = heading0 + yaw_rate * t
    states[:, HEADING] = (heading + np.pi) % (2 * np.pi) - np.pi
    states[:, VX] = 10.0
    states[:, AX] = ax
    states[:, ANGULAR_VELOCITY] = 0.7  # dropped by the interpolation
    return times, states


def test_history_states_sampling() -> None:
    times, past = past_human(heading0=3.1, yaw_rate=0.4)
    history = history_states(times, past)
    assert history.shape == (14, STATE_SIZE)
    sample_t = np.arange(-1.5, -0.15, 0.1)  # −1.5 … −0.2 s
    np.testing.assert_allclose(history[:, X], 10.0 * sample_t, atol=1e-9)
    # heading interpolated after unwrapping, then wrapped back to [−π, π)
    expected = (3.1 + 0.4 * sample_t + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(np.cos(history[:, HEADING]), np.cos(expected), atol=1e-12)
    np.testing.assert_allclose(np.sin(history[:, HEADING]), np.sin(expected), atol=1e-12)
    assert np.all(np.abs(history[:, HEADING]) <= np.pi)
    assert np.all(history[:, [STEERING_RATE, ANGULAR_VELOCITY, ANGULAR_ACCELERATION]] == 0.0)


def test_local_interpolation_fallback_agrees() -> None:
    """The module's own interpolation (used when simulation.py is absent) gives the same history."""
    from drift.scoring.reference.comfort import interpolate_linear

    times, past = past_human(ax=-2.0, heading0=3.1, yaw_rate=0.4)
    local = interpolate_linear(times, past, np.arange(times[0], times[-1], 100_000))[:-1]
    local[:, [STEERING_RATE, ANGULAR_VELOCITY, ANGULAR_ACCELERATION]] = 0.0
    np.testing.assert_allclose(local, history_states(times, past), rtol=0, atol=1e-12)


def test_history_comfort_none_is_one() -> None:
    sims = np.stack([straight(), with_column(AX, 3.0)])
    assert np.array_equal(history_comfort(None, sims), [1.0, 1.0])


def test_history_comfort_hand_built() -> None:
    sims = np.stack([straight(), straight(), with_column(AX, 3.0)])
    calm = history_states(*past_human())
    assert np.array_equal(history_comfort(calm, sims), [1.0, 1.0, 0.0])
    # an uncomfortable past fails every proposal, however smooth its own future
    harsh = history_states(*past_human(ax=3.0))
    assert np.array_equal(history_comfort(harsh, sims), [0.0, 0.0, 0.0])
    # the history uses the v2 (centre, window 8) rules over 55 states: same as comfort(·, "v2")
    combined = np.concatenate([np.broadcast_to(calm, (3, 14, STATE_SIZE)), sims], axis=1)
    assert np.array_equal(history_comfort(calm, sims), comfort(combined, "v2"))


# --- hand-built EC ------------------------------------------------------------------------------------
def smooth_drive(n: int) -> np.ndarray:
    """(n, 11): accelerating, turning, with varying yaw rate."""
    t = np.arange(n) * 0.1
    states = straight(n)
    states[:, HEADING] = 0.3 * np.sin(0.8 * t)
    states[:, AX] = 1.0 + 0.5 * np.sin(1.3 * t)
    states[:, AY] = 0.4 * np.cos(0.9 * t)
    return states


def test_extended_comfort_identical_motion_is_one() -> None:
    drive = smooth_drive(T41 + EC_OVERLAP_OFFSET)
    previous, current = drive[:T41], drive[EC_OVERLAP_OFFSET:]
    assert extended_comfort(current, previous) == 1.0
    # a steady state is identical under any shift
    assert extended_comfort(straight(), straight()) == 1.0


def test_extended_comfort_heading_rate_difference_is_zero() -> None:
    t = np.arange(T41) * 0.1
    turning = with_column(HEADING, 0.5 * t)
    assert extended_comfort(turning, straight()) == 0.0
    assert extended_comfort(straight(), turning) == 0.0
    # thresholds: rms Δ yaw rate 0.09 passes, 0.11 fails; rms Δ|a| 0.69 passes, 0.71 fails
    assert extended_comfort(with_column(HEADING, 0.09 * t), straight()) == 1.0
    assert extended_comfort(with_column(HEADING, 0.11 * t), straight()) == 0.0
    assert extended_comfort(with_column(AX, 1.69), with_column(AX, 1.0)) == 1.0
    assert extended_comfort(with_column(AX, 1.71), with_column(AX, 1.0)) == 0.0


def test_extended_comfort_thresholds_are_inclusive() -> None:
    """rms Δ yaw rate exactly 0.1 rad/s and rms Δ|a| exactly 0.7 m/s² still pass."""
    t = np.arange(T41) * 0.1
    assert extended_comfort(with_column(HEADING, 0.1 * t), straight()) == 1.0
    assert extended_comfort(with_column(AX, 1.7), with_column(AX, 1.0)) == 1.0


def test_extended_comfort_yaw_accel_uses_poly_2() -> None:
    """A heading kink in the first 0.3 s: rms Δ yaw accel is 0.089 with savgol(5, 2) (passes)
    but 0.114 with savgol(5, 3), the poly of the comfort check (would fail)."""
    t = np.arange(T41) * 0.1
    current = with_column(HEADING, 0.17 * np.maximum(0.0, 0.3 - t) ** 2)
    assert extended_comfort(current, straight()) == 1.0
    assert (
        extended_comfort(with_column(HEADING, 0.21 * np.maximum(0.0, 0.3 - t) ** 2), straight())
        == 0.0
    )


def test_extended_comfort_compares_the_overlap() -> None:
    """previous[5:41] is compared with current[0:36]: a change beyond current[35] is ignored."""
    drive = smooth_drive(T41 + EC_OVERLAP_OFFSET)
    previous, current = drive[:T41], drive[EC_OVERLAP_OFFSET:].copy()
    t_tail = np.arange(T41 - 36) * 0.1
    current[36:, HEADING] += 2.0 * t_tail**2  # hard swerve after the overlap
    assert extended_comfort(current, previous) == 1.0
    with pytest.raises(ValueError):
        extended_comfort(current, previous[:40])
