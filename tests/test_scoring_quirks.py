"""Hand-built scenes with known answers for every PDM metric and the quirks of navsim.md §3–4, §7.

Each scene is a straight road along +x (``tests/scoring_scenes.py``): the ego lane 1001, the left
lane 1002 (both on the route) and the oncoming lane 2001. Agent trajectories are 8 local poses
at 0.5 s, scored with ``score_v1`` / ``score_v2``. Where a case depends on contact (or its
absence), the test checks the simulated footprint against the track's boxes itself.

Comfort bounds (strictness, windows, each bound just inside / just outside) are covered on
hand-built state arrays in ``tests/test_scoring_comfort.py``; here comfort is only checked through
the full pipeline (a gentle and a hard-braking trajectory).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from drift.scoring.constants import HEADING, VX, VY, X, Y
from drift.scoring.metric_cache import interpolate_tracks
from drift.scoring.reference.comfort import comfort_flags, history_states
from drift.scoring.reference.pdm_score import Result, epdms, score_v1, score_v2
from tests.scoring_scenes import (
    T0_US,
    X_MAX,
    X_MIN,
    braking_trajectory,
    build_cache,
    centre_x,
    contact_steps,
    past_states,
    rect,
    simulate,
    straight_trajectory,
    track,
)

V2_MULTIPLIERS = (
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "traffic_light_compliance",
)
NC, DAC, DDC, TLC = V2_MULTIPLIERS
EP, TTC, C = "ego_progress", "time_to_collision_within_bound", "comfort"
LK, HC = "lane_keeping", "history_comfort"
ROAD = (-1.75, 8.75)  # y range of the whole carriageway (for intersection boxes)


def score(version: str, cache_kwargs: dict, poses: np.ndarray) -> Result:
    cache = build_cache(version=version, **cache_kwargs)
    return score_v1(cache, poses) if version == "v1" else score_v2(cache, poses)


def v1_formula(m: dict[str, float]) -> float:
    """navsim.md §3.13: NC·DAC·(5·EP + 5·TTC + 2·C + 0·DDC)/12."""
    return m[NC] * m[DAC] * (5 * m[EP] + 5 * m[TTC] + 2 * m[C]) / 12


def v2_formula(m: dict[str, float], ec: float = math.nan) -> float:
    """navsim.md §4.1 / §4.5: NC·DAC·DDC·TLC·(5·EP + 5·TTC + 2·LK + 2·HC [+ 2·EC])/16 (or /14)."""
    mult = m[NC] * m[DAC] * m[DDC] * m[TLC]
    weighted = 5 * m[EP] + 5 * m[TTC] + 2 * m[LK] + 2 * m[HC]
    if math.isnan(ec):
        return mult * weighted / 14
    return mult * (weighted + 2 * ec) / 16


def assert_formula(version: str, result: Result) -> None:
    expected = v1_formula(result.metrics) if version == "v1" else v2_formula(result.metrics)
    assert result.score == pytest.approx(expected, abs=1e-9)


BOTH = pytest.mark.parametrize("version", ["v1", "v2"])


# =============================================================================================
# NC (navsim.md §3.7)
# =============================================================================================
@BOTH
@pytest.mark.parametrize(
    ("kind", "length", "width", "expected"),
    [
        ("vehicle", 4.8, 2.0, 0.0),
        ("pedestrian", 0.8, 0.8, 0.0),
        ("bicycle", 1.8, 0.7, 0.0),
        ("traffic_cone", 0.5, 0.5, 0.5),
        ("barrier", 2.0, 0.5, 0.5),
        ("czone_sign", 0.5, 0.5, 0.5),
        ("generic_object", 1.0, 1.0, 0.5),
    ],
)
def test_nc_driving_into_a_stopped_object_is_at_fault(
    version: str, kind: str, length: float, width: float, expected: float
) -> None:
    """STOPPED_TRACK is at fault: 0 for vehicle / pedestrian / bicycle, 0.5 for static objects."""
    kwargs = {"agents": [track("obj", 25.0, 0.0, kind=kind, length=length, width=width)]}
    poses = straight_trajectory(10.0)
    result = score(version, kwargs, poses)
    assert contact_steps(build_cache(version=version, **kwargs), result.simulated, "obj")
    assert result.metrics[NC] == expected
    assert result.collision_time_idx > 0
    assert_formula(version, result)
    if expected == 0.0:
        assert result.score == 0.0


@BOTH
def test_nc_rear_ended_by_a_faster_car_is_not_at_fault(version: str) -> None:
    """ACTIVE_REAR (the track's centroid > 150° from the heading) is not at fault; with a slow
    ego the same car behind is also ignored by TTC (navsim.md §3.10)."""
    kwargs = {"ego_speed": 2.0, "agents": [track("fast", -8.0, 0.0, vx=6.0)]}
    result = score(version, kwargs, straight_trajectory(2.0))
    touching = contact_steps(build_cache(version=version, **kwargs), result.simulated, "fast")
    assert touching and touching[0] < 20
    assert result.metrics[NC] == 1.0
    assert result.metrics[TTC] == 1.0
    assert result.score == 1.0


@BOTH
def test_ttc_relative_angle_uses_the_unprojected_ego(version: str) -> None:
    """navsim.md §3.10: the angle is taken from the ego's rear axle at t to the track's centroid
    at t+k. A fast car from behind has passed the ego's t pose by t+0.9 s, so it counts as ahead:
    TTC 0, while NC (same car, not at fault) stays 1."""
    kwargs = {"ego_speed": 10.0, "agents": [track("fast", -12.0, 0.0, vx=15.0)]}
    result = score(version, kwargs, straight_trajectory(10.0))
    assert contact_steps(build_cache(version=version, **kwargs), result.simulated, "fast")
    assert result.metrics[NC] == 1.0
    assert result.metrics[TTC] == 0.0


@BOTH
@pytest.mark.parametrize(("ego_speed", "expected"), [(0.0, 1.0), (1.0, 0.0)])
def test_nc_stopped_ego_is_not_at_fault(version: str, ego_speed: float, expected: float) -> None:
    """A car driving into the front of a stopped ego (speed ≤ 0.05 m/s): STOPPED_EGO, NC 1. The
    same head-on contact with a moving ego hits its front bumper: ACTIVE_FRONT, NC 0."""
    kwargs = {
        "ego_speed": ego_speed,
        "agents": [track("onc", 20.0, 0.0, vx=-5.0, heading=math.pi)],
    }
    result = score(version, kwargs, straight_trajectory(ego_speed))
    touching = contact_steps(build_cache(version=version, **kwargs), result.simulated, "onc")
    assert touching
    if ego_speed == 0.0:
        assert np.all(np.hypot(result.simulated[:, VX], result.simulated[:, VY]) <= 0.05)
    assert result.metrics[NC] == expected


@BOTH
@pytest.mark.parametrize(("ego_y", "expected"), [(0.0, 1.0), (1.5, 0.0)])
def test_nc_lateral_contact_depends_on_multiple_lanes(
    version: str, ego_y: float, expected: float
) -> None:
    """A car alongside (same speed) drifts into the ego's left side: ACTIVE_LATERAL. Not at fault
    while the ego is inside lane 1001 (y ∈ [−1.15, 1.15]); at fault while it straddles lanes
    1001 / 1002 (y ∈ [0.35, 2.65], MULTIPLE_LANES)."""
    car = track("side", 1.461, ego_y + 3.5, vx=10.0, vy=-0.5, length=4.0)  # centre by centre
    kwargs = {"ego_speed": 10.0, "ego_y": ego_y, "agents": [car]}
    result = score(version, kwargs, straight_trajectory(10.0, y=0.0))
    assert np.all(result.simulated[:, Y] == ego_y)
    touching = contact_steps(build_cache(version=version, **kwargs), result.simulated, "side")
    assert touching and touching[0] > 20
    assert result.metrics[NC] == expected
    assert result.metrics[DAC] == 1.0


@BOTH
@pytest.mark.parametrize(("first_speed", "expected"), [(0.0, 0.0), (0.3, 1.0)])
def test_nc_first_sighting_decides_stopped(
    version: str, first_speed: float, expected: float
) -> None:
    """navsim.md §3.5 / §7 item 4: a track is 'stopped' by its first sighting. This car waits
    behind the ego, then rear-ends it at 16 m/s: counted as STOPPED_TRACK (at fault, NC 0) when
    its first box reports speed 0, ACTIVE_REAR (NC 1) when the first box reports 0.3 m/s —
    the boxes are otherwise identical."""
    boxes, x, v = [], -9.0, 0.0
    for k in range(51):
        boxes.append(
            {
                "token": "late",
                "type": "vehicle",
                "is_agent": True,
                "x": x,
                "y": 0.0,
                "heading": 0.0,
                "length": 4.8,
                "width": 2.0,
                "vx": first_speed if k == 0 else v,
                "vy": 0.0,
            }
        )
        if k >= 5:
            v = 16.0
        x += v * 0.1
    kwargs = {"agents": [boxes]}
    result = score(version, kwargs, straight_trajectory(10.0))
    assert contact_steps(build_cache(version=version, **kwargs), result.simulated, "late")
    assert result.metrics[NC] == expected


def test_v2_log_replay_drops_tracks_touching_the_ego_at_t0() -> None:
    """navsim.md §4.6: the v2 non-reactive policy removes every track whose box meets the ego box
    at t = 0; v1 keeps it (a cone under the ego's front: v1 NC 0.5 at step 0, v2 NC 1)."""
    cone = track("cone", 3.0, 0.0, kind="traffic_cone", length=0.5, width=0.5)
    v1 = score("v1", {"agents": [cone]}, straight_trajectory(10.0))
    v2 = score("v2", {"agents": [cone]}, straight_trajectory(10.0))
    assert (v1.metrics[NC], v1.collision_time_idx) == (0.5, 0)
    assert v2.metrics[NC] == 1.0 and v2.metrics[TTC] == 1.0


# =============================================================================================
# TTC (navsim.md §3.10)
# =============================================================================================
@BOTH
@pytest.mark.parametrize(("gap", "expected"), [(0.3, 0.0), (1.0, 1.0)])
def test_ttc_closing_on_a_car_ahead(version: str, gap: float, expected: float) -> None:
    """The ego, at 1 m/s and braking hard (−4 m/s²), stops at once (its trajectory holds the
    origin) ``gap`` metres short of a stopped car in its lane: no contact, NC 1. At t = 0 the
    0.9 s constant-velocity projection (0.9 m ahead) reaches the car behind a 0.3 m gap (TTC 0),
    not behind a 1.0 m gap (TTC 1). (The LQR's smooth braking makes this the practical way to
    close on a car within 0.9 s without touching it.)"""
    poses = np.zeros((8, 3))
    ego = {"ego_speed": 1.0, "ego_accel": (-4.0, 0.0)}
    free = simulate(build_cache(version=version, **ego), poses)[1]
    front = free[:, X].max() + 4.049  # heading 0: rear axle + front length
    assert front + 0.3 < free[0, X] + 4.049 + 0.9 * free[0, VX] < front + 1.0
    kwargs = {**ego, "agents": [track("stopped", front + gap + 2.4, 0.0)]}
    result = score(version, kwargs, poses)
    assert not contact_steps(build_cache(version=version, **kwargs), result.simulated, "stopped")
    assert result.metrics[NC] == 1.0
    assert result.metrics[TTC] == expected


@BOTH
@pytest.mark.parametrize(("in_intersection", "expected"), [(False, 1.0), (True, 0.0)])
def test_ttc_side_car_counts_only_in_an_intersection(
    version: str, in_intersection: bool, expected: float
) -> None:
    """A car crossing from the left meets the slow ego's side (≈ 55–65° off its heading: neither
    ahead nor behind). TTC ignores it in a single lane, but not when the rear axle is inside an
    INTERSECTION polygon. NC is 1 either way (lateral, single lane), and NC's ignore list does not
    leak into TTC (navsim.md §7 item 4: separate lists; NC runs first)."""
    box = (-20.0, 60.0, *ROAD) if in_intersection else None
    car = track("cross", 3.5, 7.2, vy=-2.0, heading=-math.pi / 2, length=4.0, width=1.8)
    kwargs = {"ego_speed": 1.0, "intersection": box, "agents": [car]}
    result = score(version, kwargs, straight_trajectory(1.0))
    assert contact_steps(build_cache(version=version, **kwargs), result.simulated, "cross")
    assert result.metrics[NC] == 1.0
    assert result.metrics[TTC] == expected


@BOTH
@pytest.mark.parametrize(("ego_speed", "expected"), [(0.0, 1.0), (0.004, 1.0), (0.006, 0.0)])
def test_ttc_skips_steps_below_5mm_per_s(version: str, ego_speed: float, expected: float) -> None:
    """A car heads into the (nearly) stopped ego. TTC skips every step whose ego speed is below
    5e-3 m/s; at 0.006 m/s the t = 0 projections meet the car (ahead): TTC 0. NC is 1 throughout
    (STOPPED_EGO, ≤ 0.05 m/s)."""
    kwargs = {
        "ego_speed": ego_speed,
        "agents": [track("onc", 12.0, 0.0, vx=-5.0, heading=math.pi)],
    }
    result = score(version, kwargs, np.zeros((8, 3)))
    speed = np.hypot(result.simulated[:, VX], result.simulated[:, VY])
    assert (speed.max() < 5e-3) == (expected == 1.0)
    assert contact_steps(build_cache(version=version, **kwargs), result.simulated, "onc")
    assert result.metrics[NC] == 1.0
    assert result.metrics[TTC] == expected


# =============================================================================================
# DAC (navsim.md §3.8, §2: strict containment)
# =============================================================================================
@BOTH
@pytest.mark.parametrize(
    ("offset", "expected"), [(0.0, 0.0), (-1e-9, 1.0), (1e-9, 0.0)], ids=["on", "inside", "out"]
)
def test_dac_corner_on_the_boundary_is_outside(
    version: str, offset: float, expected: float
) -> None:
    """The ego drives exactly along y = 0, heading 0, so its right corners sit at y = −1.1485.
    The road's right edge is put exactly there (on the boundary: outside), 1e-9 m beyond (inside)
    or 1e-9 m short (outside)."""
    kwargs = {"road_right": -1.1485 + offset}
    result = score(version, kwargs, straight_trajectory(10.0))
    assert np.all(result.simulated[:, Y] == 0.0) and np.all(result.simulated[:, HEADING] == 0.0)
    assert result.metrics[DAC] == expected
    if expected == 0.0:
        assert result.score == 0.0


# =============================================================================================
# EP (navsim.md §3.11 [v1], §4.3 [v2])
# =============================================================================================
def raw_progress(cache_kwargs: dict, poses: np.ndarray) -> tuple[float, float]:
    """(PDM-Closed, agent) raw progress: centre displacement along the straight centerline."""
    states = simulate(build_cache(**cache_kwargs), poses)
    return tuple(max(0.0, float(centre_x(s)[-1] - centre_x(s)[0])) for s in states)


@BOTH
def test_ep_best_progress_below_5m_gives_one(version: str) -> None:
    kwargs = {"ego_speed": 1.0}
    poses = straight_trajectory(0.5)
    pdm, agent = raw_progress(kwargs, poses)
    assert max(pdm, agent) < 5.0 and agent < 0.8 * pdm
    assert score(version, kwargs, poses).metrics[EP] == 1.0


def test_ep_below_5m_is_zeroed_by_a_failed_multiplier_in_v1_only() -> None:
    """Slow ego into a stopped car (NC 0): below the threshold v1 sets EP 0 where NC·DAC = 0,
    v2 keeps EP 1 (navsim.md §4.3: no zeroing)."""
    kwargs = {"ego_speed": 1.0, "agents": [track("parked", 8.0, 0.0)]}
    poses = straight_trajectory(1.0)
    assert max(raw_progress(kwargs, poses)) < 5.0
    v1, v2 = score("v1", kwargs, poses), score("v2", kwargs, poses)
    assert v1.metrics[NC] == 0.0 and v2.metrics[NC] == 0.0
    assert v1.metrics[EP] == 0.0
    assert v2.metrics[EP] == 1.0


@BOTH
def test_ep_above_5m_is_the_ratio_to_the_best(version: str) -> None:
    kwargs = {"ego_speed": 10.0, "pdm_speed": 10.0}
    poses = straight_trajectory(7.0)
    pdm, agent = raw_progress(kwargs, poses)
    assert pdm > 5.0 and 0.5 < agent / pdm < 0.95
    result = score(version, kwargs, poses)
    assert result.raw_progress_m == pytest.approx(agent, abs=1e-9)
    assert result.metrics[EP] == pytest.approx(agent / pdm, abs=1e-9)


def test_ep_v1_halved_by_a_static_collision_v2_not_masked() -> None:
    """The agent (8 m/s, shifted 0.9 m left) clips a cone that the PDM-Closed reference (10 m/s,
    y = 0) passes: NC 0.5. v1 normalises the *masked* progress 0.5·raw; v2 divides the raw
    progress by max(raw·mult) (navsim.md §3.11, §4.3)."""
    cone = track("cone", 25.0, 1.6, kind="traffic_cone", length=0.5, width=0.5)
    kwargs = {"ego_speed": 10.0, "agents": [cone]}
    t = 0.5 * (np.arange(8) + 1)
    x = np.where(t < 1.0, 10.0 * t - t**2, 8.0 * t + 1.0)  # 10 → 8 m/s over the first second
    poses = np.stack([x, 0.9 * np.minimum(t / 2, 1.0), np.zeros(8)], axis=-1)
    states = simulate(build_cache(**kwargs), poses)
    assert not contact_steps(build_cache(**kwargs), states[0], "cone")
    assert contact_steps(build_cache(**kwargs), states[1], "cone")
    pdm, _ = raw_progress(kwargs, poses)
    v1, v2 = score("v1", kwargs, poses), score("v2", kwargs, poses)
    agent = v1.raw_progress_m
    assert v1.metrics[NC] == 0.5 and v2.metrics[NC] == 0.5
    assert 0.5 * agent < pdm and agent < pdm
    assert v1.metrics[EP] == pytest.approx(0.5 * agent / pdm, abs=1e-9)
    assert v2.metrics[EP] == pytest.approx(agent / pdm, abs=1e-9)
    assert_formula("v1", v1)
    assert_formula("v2", v2)


@BOTH
def test_ep_ignores_a_crashing_reference(version: str) -> None:
    """navsim.md §7 item 3: PDM-Closed only normalises EP, and its progress is masked too. Here
    it drives into a stopped car (mult 0) while the agent brakes short of it: the agent is the
    best proposal (EP 1); without the car, PDM-Closed's 40 m would normalise the agent's ~25 m."""
    poses = braking_trajectory(10.0, 2.0)
    crash = score(version, {"agents": [track("stopped", 40.0, 0.0)]}, poses)
    free = score(version, {}, poses)
    assert crash.metrics[NC] == 1.0
    assert crash.metrics[EP] == 1.0
    pdm, agent = raw_progress({}, poses)
    assert free.metrics[EP] == pytest.approx(agent / pdm, abs=1e-9) and free.metrics[EP] < 0.7


# =============================================================================================
# Comfort (navsim.md §3.12) — pipeline only; bounds in tests/test_scoring_comfort.py
# =============================================================================================
def test_comfort_through_the_pipeline() -> None:
    gentle = score("v1", {}, straight_trajectory(10.0))
    assert gentle.metrics[C] == 1.0
    hard = score("v1", {}, braking_trajectory(10.0, 6.0))
    assert hard.metrics[C] == 0.0
    flags = {k: bool(v[0]) for k, v in comfort_flags(hard.simulated[None], "v1").items()}
    assert [k for k, ok in flags.items() if not ok] == ["lon_acceleration"]
    assert_formula("v1", hard)


# =============================================================================================
# DDC (navsim.md §3.9, §4.1)
# =============================================================================================
@BOTH
@pytest.mark.parametrize(
    ("speed", "expected"),
    [(8.0, 0.0), (5.6, 0.0), (3.0, 0.5), (1.9, 0.5), (1.7, 1.0)],
)
def test_ddc_distance_in_the_oncoming_lane(version: str, speed: float, expected: float) -> None:
    """The ego drives in the oncoming lane (centre in no route lane) at constant speed. The 1 s
    window [t−10, t] holds 11 displacements (inclusive ends), so 5.6 m/s gives 6.16 m > 6 (0)
    and 1.9 m/s gives 2.09 m ≥ 2 (0.5). DDC has weight 0 in v1 (the score ignores it) and is a
    multiplier in v2."""
    result = score(version, {"ego_speed": speed, "ego_y": 7.0}, straight_trajectory(speed))
    assert result.metrics[DDC] == expected
    assert result.metrics[DAC] == 1.0 and result.metrics[NC] == 1.0
    assert_formula(version, result)
    if version == "v1":
        assert result.score == pytest.approx(1.0, abs=1e-9)


def test_ddc_v2_ignores_distance_inside_an_intersection() -> None:
    kwargs = {"ego_speed": 8.0, "ego_y": 7.0, "intersection": (-20.0, 80.0, *ROAD)}
    poses = straight_trajectory(8.0)
    assert score("v1", kwargs, poses).metrics[DDC] == 0.0
    assert score("v2", kwargs, poses).metrics[DDC] == 1.0


# =============================================================================================
# LK (navsim.md §4.1)
# =============================================================================================
def centre_at(step: int) -> float:
    """x of the ego centre at a step when driving at 10 m/s from the origin (1.461 + 1 m/step)."""
    return 1.461 + step


def detour_centerline(*spans: tuple[int, int], depth: float = 1.0) -> np.ndarray:
    """A centerline along y = 0 with a rectangular detour to y = −depth under each span of steps:
    the 10 m/s ego centre is > 0.5 m away exactly at the steps first … last (0.5 m margins)."""
    points = [(X_MIN, 0.0)]
    for first, last in spans:
        x1, x2 = centre_at(first) - 1.0, centre_at(last) + 1.0
        points += [(x1, 0.0), (x1, -depth), (x2, -depth), (x2, 0.0)]
    points.append((X_MAX, 0.0))
    return np.array([(x, y, 0.0) for x, y in points])


def box_over_steps(first: int, last: int) -> tuple[float, float, float, float]:
    return (centre_at(first) - 0.5, centre_at(last) + 0.5, *ROAD)


@pytest.mark.parametrize(
    ("spans", "intersection", "expected"),
    [
        ([(10, 28)], None, 1.0),  # 19 consecutive steps off
        ([(10, 29)], None, 0.0),  # 20 consecutive steps off
        ([(5, 14), (16, 25)], None, 1.0),  # 10 + 10, reset by step 15 back on the line
        ([(10, 29)], (14, 15), 1.0),  # 20 off, 2 of them in an intersection: only 18 count
        ([(10, 31)], (20, 21), 0.0),  # 22 off, 2 skipped: 20 counted, the skip does not reset
        ([(21, 45)], None, 0.0),  # centre off at steps 21 … 40 (the rear axle only at 22 … 40)
        ([(22, 45)], None, 1.0),  # centre off at steps 22 … 40: 19
    ],
    ids=["19", "20", "reset", "skip-not-counted", "skip-not-reset", "centre-20", "centre-19"],
)
def test_lk_consecutive_steps_off_the_centerline(
    spans: list[tuple[int, int]], intersection: tuple[int, int] | None, expected: float
) -> None:
    kwargs = {
        "centerline": detour_centerline(*spans),
        "intersection": None if intersection is None else box_over_steps(*intersection),
    }
    result = score("v2", kwargs, straight_trajectory(10.0))
    np.testing.assert_allclose(centre_x(result.simulated), 1.461 + np.arange(41), atol=1e-6)
    assert result.metrics[LK] == expected


# =============================================================================================
# HC (navsim.md §4.4)
# =============================================================================================
@pytest.mark.parametrize(
    ("history", "expected"),
    [(None, 1.0), ((-3.0, -3.0, -3.0, -3.0), 1.0), ((2.3, 2.3, 2.3, -3.0), 0.0)],
    ids=["no-history", "smooth", "acceleration-gap"],
)
def test_hc_history_comfort(history: tuple | None, expected: float) -> None:
    """The ego brakes at 3 m/s² from 15 m/s. A consistent braking past (or none) is comfortable;
    a past accelerating at +2.3 m/s² right before the −3 m/s² present fails the lon-jerk bound
    over the 14 + 41 states (every acceleration alone is within its bounds)."""
    past = None if history is None else past_states(15.0, history)
    kwargs = {"ego_speed": 15.0, "ego_accel": (-3.0, 0.0), "past_states": past}
    result = score("v2", kwargs, braking_trajectory(15.0, 3.0))
    assert result.metrics[HC] == expected
    assert comfort_flags(result.simulated[None], "v2")["lon_jerk"][0]
    if history is not None and expected == 0.0:
        cache = build_cache(version="v2", **kwargs)
        history = history_states(cache.past_times_us, cache.past_states)
        full = np.concatenate([history, result.simulated])[None]
        flags = {k: bool(v[0]) for k, v in comfort_flags(full, "v2").items()}
        assert [k for k, ok in flags.items() if not ok] == ["lon_jerk"]


# =============================================================================================
# EC (navsim.md §4.5) and the final EPDMS
# =============================================================================================
def ec_scene(predecessor: np.ndarray | None) -> tuple[Result, Result | None]:
    """The agent at 10 m/s with a faster PDM-Closed (EP < 1); its predecessor is scored 0.5 s
    earlier, 5 m back."""
    past = past_states(10.0)
    current = score_v2(
        build_cache(10.0, version="v2", pdm_speed=12.0, past_states=past),
        straight_trajectory(10.0),
    )
    if predecessor is None:
        return current, None
    prev_cache = build_cache(
        10.0,
        version="v2",
        pdm_speed=12.0,
        ego_x=-5.0,
        time_us=T0_US - 500_000,
        past_states=past_states(10.0, ego_x=-5.0),
    )
    return current, score_v2(prev_cache, predecessor)


@pytest.mark.parametrize(
    ("predecessor", "expected"),
    [(straight_trajectory(10.0), 1.0), (braking_trajectory(10.0, 3.0), 0.0)],
    ids=["matching", "braking"],
)
def test_ec_with_a_predecessor(predecessor: np.ndarray, expected: float) -> None:
    current, prev = ec_scene(predecessor)
    m = current.metrics
    assert m[EP] < 0.95 and m[TTC] == 1.0 and m[HC] == 1.0
    ec, final = epdms(current, prev)
    assert ec == expected
    assert final == pytest.approx(
        (5 * m[EP] + 5 * m[TTC] + 2 * m[LK] + 2 * m[HC] + 2 * ec) / 16, abs=1e-9
    )


def test_ec_without_a_predecessor_drops_from_the_denominator() -> None:
    current, _ = ec_scene(None)
    m = current.metrics
    ec, final = epdms(current, None)
    assert math.isnan(ec)
    expected = (5 * m[EP] + 5 * m[TTC] + 2 * m[LK] + 2 * m[HC]) / 14
    assert final == pytest.approx(expected, abs=1e-9)
    assert current.score == pytest.approx(expected, abs=1e-9)
    assert final != pytest.approx((5 * m[EP] + 5 * m[TTC] + 2 * m[LK] + 2 * m[HC]) / 16)


# =============================================================================================
# Human false-positive filter (navsim.md §4.2)
# =============================================================================================
def test_human_filter_replaces_a_human_zero() -> None:
    """The logged human drives into the same stopped car (NC 0, TTC 0): the agent's NC 0 and
    TTC 0 become 1, multiplicative_metrics_prod and the final EPDMS are recomputed from the
    filtered values (fix 359c7f7); the scorer's pdm_score keeps its value from before the filter
    (navsim.md §4.1 / §4.2: the filter skips it)."""
    kwargs = {
        "agents": [track("parked", 25.0, 0.0)],
        "human_trajectory": straight_trajectory(10.0),
    }
    plain = score_v2(build_cache(version="v2", **kwargs), straight_trajectory(10.0), False)
    filtered = score("v2", kwargs, straight_trajectory(10.0))
    assert plain.metrics[NC] == 0.0 and plain.metrics[TTC] == 0.0 and plain.score == 0.0
    assert filtered.metrics[NC] == 1.0 and filtered.metrics[TTC] == 1.0
    assert filtered.metrics["multiplicative_metrics_prod"] == 1.0
    assert filtered.score == plain.score == 0.0  # pdm_score: from before the filter
    _, final = epdms(filtered, None)
    assert final == pytest.approx(v2_formula(filtered.metrics), abs=1e-9)
    assert final == pytest.approx(1.0, abs=1e-9)


def test_pdm_score_is_from_before_the_human_filter_on_both_paths() -> None:
    """The filtered case above on the fast path too: the same filtered sub-scores, pdm_score 0
    (unfiltered), final EPDMS 1 (filtered) from epdms and epdms_batch."""
    from drift.scoring.fast import epdms_batch, score_batch

    cache = build_cache(
        version="v2",
        agents=[track("parked", 25.0, 0.0)],
        human_trajectory=straight_trajectory(10.0),
    )
    poses = straight_trajectory(10.0)
    reference = score_v2(cache, poses)
    (fast,) = score_batch([cache], poses[None], "v2")
    assert fast.metrics == reference.metrics and reference.metrics[NC] == 1.0
    assert fast.score == reference.score == 0.0
    finals = (epdms(reference, None)[1], epdms_batch([fast], [None])[0][1])
    assert finals == pytest.approx((1.0, 1.0), abs=1e-9)


def test_human_filter_keeps_a_human_half() -> None:
    """The human hits the same cone (NC 0.5, TTC 0): only the 0 is filtered; NC 0.5 stays."""
    kwargs = {
        "agents": [track("cone", 25.0, 0.0, kind="traffic_cone", length=0.5, width=0.5)],
        "human_trajectory": straight_trajectory(10.0),
    }
    plain = score_v2(build_cache(version="v2", **kwargs), straight_trajectory(10.0), False)
    filtered = score("v2", kwargs, straight_trajectory(10.0))
    assert plain.metrics[NC] == 0.5 and plain.metrics[TTC] == 0.0
    assert filtered.metrics[NC] == 0.5 and filtered.metrics[TTC] == 1.0
    assert filtered.score == plain.score  # pdm_score: from before the filter
    assert epdms(filtered, None)[1] == pytest.approx(0.5, abs=1e-9)


# =============================================================================================
# TLC (navsim.md §4.1)
# =============================================================================================
@pytest.mark.parametrize(
    ("red", "expected"),
    [
        ({k: [rect(20.0, 24.0, -1.75, 1.75)] for k in range(41)}, 0.0),  # driven through
        ({0: [rect(2.0, 4.0, -1.75, 1.75)]}, 0.0),  # under the ego at t = 0 only
        ({k: [rect(60.0, 64.0, -1.75, 1.75)] for k in range(41)}, 1.0),  # never reached
    ],
    ids=["crossed", "t0", "far"],
)
def test_tlc_red_light(red: dict, expected: float) -> None:
    """Red-light polygons fail TLC (a multiplier: EPDMS 0) and are ignored by NC and TTC."""
    result = score("v2", {"red_lights": red}, straight_trajectory(10.0))
    assert result.metrics[TLC] == expected
    assert result.metrics[NC] == 1.0 and result.metrics[TTC] == 1.0
    _, final = epdms(result, None)
    if expected == 0.0:
        assert result.score == 0.0 and final == 0.0
    else:
        assert final == pytest.approx(1.0, abs=1e-9)


# =============================================================================================
# Observation quirks (navsim.md §3.5, §7 item 5)
# =============================================================================================
def box(token: str, x: float, kind: str = "vehicle") -> dict:
    agent = kind == "vehicle"
    return {
        "token": token,
        "type": kind,
        "is_agent": agent,
        "x": x,
        "y": 0.0,
        "heading": 0.0,
        "length": 4.0,
        "width": 2.0,
        "vx": 2.0 if agent else None,
        "vy": 0.0 if agent else None,
    }


def test_single_frame_track_is_copied_into_every_step() -> None:
    frames = [[], [], [box("once", 7.0, "generic_object")]] + [[] for _ in range(8)]
    steps = interpolate_tracks(frames, 51)
    assert all(len(s) == 1 and s[0]["x"] == 7.0 for s in steps)


def test_track_exists_only_between_first_and_last_sighting() -> None:
    frames = [[], [box("car", 0.0)], [box("car", 1.0)], [box("car", 2.0)]] + [[]] * 7
    steps = interpolate_tracks(frames, 51)
    present = [k for k, s in enumerate(steps) if s]
    assert present == list(range(5, 16))
    np.testing.assert_allclose([steps[k][0]["x"] for k in present], 0.2 * np.arange(11))


# =============================================================================================
# nuPlan's relative-angle edge case (found while writing these tests, now matched)
# =============================================================================================
def test_ttc_track_centred_on_the_rear_axle_is_not_ahead() -> None:
    """v1 (no log-replay removal): a car moving with the ego whose box is centred exactly on the
    ego's rear axle at t = 0. NC: not behind, bumper clear → lateral, single lane → ignored.
    TTC at t = 0, k = 0: NaN angle → not ahead; single lane, no intersection → ignored → TTC 1."""
    result = score("v1", {"agents": [track("twin", 0.0, 0.0, vx=10.0)]}, straight_trajectory(10.0))
    assert result.metrics[NC] == 1.0
    assert result.metrics[TTC] == 1.0


ON_LINE_THETA = 0.7  # rad: a heading whose cos / sin are inexact (at 0 the dot product is exact)
ON_LINE_ORIGIN = np.array([500.0, 300.0])  # rear axle, global


def _on_line_track() -> tuple[float, np.ndarray]:
    """A box on the ego's heading line (heading ON_LINE_THETA, its centre d m ahead of the rear
    axle) whose shapely centroid gives a dot product that rounds past 1 on this CPU, in the
    reference's expression and in the fast path's: (d, centroid). Searched, as which d round
    up depends on the CPU's arithmetic."""
    from shapely.geometry import Polygon

    from drift.data.geometry import box_corners

    heading = np.array([np.cos(ON_LINE_THETA), np.sin(ON_LINE_THETA)])
    # the box's rear (d − 2.4) behind the front of the t = 0 box projected 0.9 s at 10 m/s
    # (13.05 m) and ahead of the braking ego's front at 0.9 s (11.6 m)
    for d in np.linspace(14.3, 15.3, 2001):
        centre = ON_LINE_ORIGIN + d * heading
        box = np.array([[*centre, ON_LINE_THETA, 4.8, 2.0]])
        centroid = np.asarray(Polygon(box_corners(box)[0]).centroid.coords[0])
        v = centroid - ON_LINE_ORIGIN
        norm = np.sqrt(v[0] * v[0] + v[1] * v[1])
        reference = heading @ (v / np.linalg.norm(v))  # nuPlan's expression, unclipped
        fast = heading[0] * (v[0] / norm) + heading[1] * (v[1] / norm)
        if reference > 1.0 and fast > 1.0:
            return float(d), centroid
    raise AssertionError("no on-line point whose dot product rounds past 1 on this CPU")


@BOTH
def test_ttc_track_on_the_heading_line_is_ahead_whatever_the_rounding(version: str) -> None:
    """navsim.md §3.7: a track exactly on the ego's heading line, its dot product rounding one ulp
    past 1 (nuPlan's unclipped arccos: NaN, neither ahead nor behind, so TTC ignores it). Clipped
    to [−1, 1] it is 0°, ahead: the t = 0 box projected 0.9 s meets it, TTC 0 at t = 0, on the
    reference path and on the fast path. The ego brakes, so its own box never touches it (NC 1)."""
    from drift.scoring.fast import score_batch
    from drift.scoring.fast.metrics import relative_angles
    from drift.scoring.metric_cache import observation_from_tracks
    from drift.scoring.reference.metrics import relative_angle
    from tests.test_scoring_properties import transform_cache

    d, centroid = _on_line_track()
    pose = np.array([*ON_LINE_ORIGIN, ON_LINE_THETA])
    heading = np.array([np.cos(ON_LINE_THETA), np.sin(ON_LINE_THETA)])
    with np.errstate(invalid="ignore"):
        v = centroid - ON_LINE_ORIGIN
        assert np.isnan(np.arccos(heading @ (v / np.linalg.norm(v))))  # nuPlan's answer: NaN
    assert relative_angle(pose, centroid) == 0.0
    assert relative_angles(pose[None], centroid[None])[0] == 0.0

    cache = transform_cache(build_cache(10.0, version=version), ON_LINE_THETA, ON_LINE_ORIGIN)
    centre = ON_LINE_ORIGIN + d * heading
    step = {"token": "on_line", "type": "vehicle", "is_agent": True, "x": centre[0],
            "y": centre[1], "heading": ON_LINE_THETA, "length": 4.8, "width": 2.0,
            "vx": 0.0, "vy": 0.0}  # fmt: skip
    steps = len(cache.observation.steps)
    per_step = [[dict(step)] if k == 9 else [] for k in range(steps)]  # seen at 0.9 s only
    red = [([], []) for _ in range(steps)] if version == "v2" else None
    cache.observation = observation_from_tracks(per_step, red)
    np.testing.assert_allclose(cache.ego_state[:3], pose, atol=1e-9)
    poses = braking_trajectory(10.0, 6.0)
    reference = score_v1(cache, poses) if version == "v1" else score_v2(cache, poses)
    (fast,) = score_batch([cache], poses[None], version)
    for result in (reference, fast):
        assert result.metrics[NC] == 1.0
        assert result.metrics[TTC] == 0.0 and result.ttc_time_idx == 0
