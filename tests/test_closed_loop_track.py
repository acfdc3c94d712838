"""Closed-loop tracking (drift/closed_loop/track.py) against the scorer's own simulation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drift.closed_loop.track import initial_state, state_vectors, track_plan
from drift.data.cache import SceneCache
from drift.data.geometry import global_to_local
from drift.data.scene import CURRENT_STATE
from drift.errors import DriftError
from drift.scoring.constants import HEADING, X, Y
from drift.scoring.metric_cache import from_scene
from drift.scoring.reference.pdm_score import simulate_trajectory

# measured on the 12 scored_cache scenes: at most 0.385 m between replanning every 0.5 s on the
# logged poses and the scorer's single 4 s simulation of the first plan (both track the log)
MAX_REPLANNED_DEVIATION_M = 0.5


def test_human_tracked_decision_by_decision_stays_on_the_scorers_simulation(
    scored_cache: Path,
) -> None:
    """Decision 0 is the scorer's simulation of the human plan bit for bit (0.5 s); replanning
    on the logged poses every 0.5 s stays within 0.5 m of it over 4 s, and the tracker state
    (steering, acceleration) carries over from one decision to the next."""
    cache = SceneCache(scored_cache)
    for token in cache.tokens:
        scene = cache.scene(token)
        metric_cache = from_scene(scene, cache.map(scene.map_name))
        state = initial_state(scene)
        assert np.array_equal(state, metric_cache.ego_state)
        scorer = simulate_trajectory(metric_cache, scene.human_trajectory(), False)[0]
        for time_us in (metric_cache.time_us, 0):
            first = track_plan(state, scene.human_trajectory(), time_us)
            assert np.array_equal(first, scorer[:6]), token
        driven, logged = [state], scene.ego_states
        for decision in range(8):
            now = CURRENT_STATE + 5 * decision
            future = np.minimum(now + 5 * np.arange(1, 9), len(logged) - 1)  # held at 5.0 s
            plan = global_to_local(logged[future, :3], state[[X, Y, HEADING]])
            if decision == 0:  # the scorer's plan: the scene's float32 human trajectory
                plan = scene.human_trajectory()
            tracked = track_plan(state, plan, metric_cache.time_us + 500_000 * decision)
            assert np.array_equal(tracked[0], state)  # row 0 is the state given
            driven.extend(tracked[1:])
            state = tracked[-1]
        driven = np.asarray(driven)
        assert driven.shape == scorer.shape == (41, 11)
        assert np.array_equal(driven[:6], scorer[:6])
        deviation = np.hypot(*(driven[:, :2] - scorer[:, :2]).T)
        assert deviation.max() < MAX_REPLANNED_DEVIATION_M, (token, deviation.max())


def test_state_vectors_and_bad_plans_refused() -> None:
    ego = np.arange(14, dtype=np.float64).reshape(2, 7)
    states = state_vectors(ego)
    assert states.shape == (2, 11)
    assert np.array_equal(states[:, :7], ego) and not states[:, 7:].any()
    state = np.zeros(11)
    with pytest.raises(DriftError, match="plan of shape"):
        track_plan(state, np.zeros((4, 3)))
    with pytest.raises(DriftError, match="NaN"):
        track_plan(state, np.full((8, 3), np.nan))
    with pytest.raises(DriftError, match="expected \\(n, 7\\)"):
        state_vectors(np.zeros((3, 3)))


def test_perfect_tracking_follows_the_plan_exactly() -> None:
    """nuPlan's perfect tracking: the ego is on the plan's interpolated poses at every 0.1 s step,
    with the velocity, acceleration and yaw rate of that motion."""
    from drift.closed_loop.track import perfect_track
    from drift.scoring.constants import ANGULAR_VELOCITY, AX, HEADING, VX, VY, X, Y

    state = np.zeros(11)
    state[[X, Y, HEADING, VX]] = [10.0, -4.0, 0.5, 6.0]
    t = 0.5 * np.arange(1, 9)
    turning = np.column_stack([6.0 * t, np.zeros(8), 0.2 * t])  # 6 m/s, heading 0.2 rad/s
    rows = perfect_track(state, turning)
    assert rows.shape == (6, 11) and np.array_equal(rows[0], state)
    c, s = np.cos(0.5), np.sin(0.5)
    expected_x = 10.0 + c * 6.0 * 0.1 * np.arange(6)
    assert np.allclose(rows[:, X], expected_x) and np.allclose(
        rows[:, HEADING], 0.5 + 0.02 * np.arange(6)
    )
    assert np.allclose(rows[1:, ANGULAR_VELOCITY], 0.2)
    assert np.allclose(np.hypot(rows[1:, VX], rows[1:, VY]), 6.0)
    assert np.allclose(rows[:, Y], -4.0 + s * 6.0 * 0.1 * np.arange(6))  # rotated by the heading
    straight = perfect_track(state, np.column_stack([6.0 * t, np.zeros(8), np.zeros(8)]))
    assert np.allclose(straight[1:, VX], 6.0) and np.allclose(straight[2:, AX], 0.0)
