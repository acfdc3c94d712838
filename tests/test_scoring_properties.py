"""Property tests of the PDM scorer on the golden metric caches (navsim.md §3–4).

1. Every sub-score lies in its allowed set for random smooth trajectories.
2. The scores are invariant to a rigid transform (rotation + translation, up to UTM-like
   offsets) of every global coordinate of the metric cache: the agent trajectory is local.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drift.scoring.constants import HEADING, X, Y
from drift.scoring.metric_cache import MetricCache, Observation, from_golden
from drift.scoring.reference.pdm_score import epdms, score_v1, score_v2

GOLDEN = Path(__file__).parent / "data" / "golden"
SETTINGS = settings(
    max_examples=30,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)

ALLOWED_V1 = {
    "no_at_fault_collisions": {0.0, 0.5, 1.0},
    "drivable_area_compliance": {0.0, 1.0},
    "driving_direction_compliance": {0.0, 0.5, 1.0},
    "time_to_collision_within_bound": {0.0, 1.0},
    "comfort": {0.0, 1.0},
}
ALLOWED_V2 = {
    "no_at_fault_collisions": {0.0, 0.5, 1.0},
    "drivable_area_compliance": {0.0, 1.0},
    "driving_direction_compliance": {0.0, 0.5, 1.0},
    "traffic_light_compliance": {0.0, 1.0},
    "time_to_collision_within_bound": {0.0, 1.0},
    "lane_keeping": {0.0, 1.0},
    "history_comfort": {0.0, 1.0},
}


@functools.cache
def golden_scenes(version: str) -> tuple[dict, ...]:
    return tuple(json.loads((GOLDEN / f"golden_{version}.json").read_text())["scenes"])


@functools.cache
def golden_cache(version: str, index: int, prev: bool = False) -> MetricCache:
    return from_golden(golden_scenes(version)[index], version, prev=prev)


NUM_SCENES = 6  # both golden files hold the same 6 scenes


@st.composite
def smooth_trajectories(draw: st.DrawFn) -> np.ndarray:
    """(8, 3) local poses at 0.5 s of a unicycle with a linear speed and curvature profile."""
    v0 = draw(st.floats(0.0, 16.0))
    accel = draw(st.floats(-4.0, 3.0))
    kappa0 = draw(st.floats(-0.06, 0.06))
    kappa_rate = draw(st.floats(-0.03, 0.03))
    lateral = draw(st.floats(-1.5, 1.5))  # an extra gentle sideways drift (lane-change like)
    dt = 0.01
    t = np.arange(1, 401) * dt
    speed = np.maximum(0.0, v0 + accel * t)
    heading = np.cumsum(speed * (kappa0 + kappa_rate * t) * dt)
    x = np.cumsum(speed * np.cos(heading) * dt)
    y = np.cumsum(speed * np.sin(heading) * dt) + lateral * (1 - np.cos(np.pi * t / 4.0)) / 2
    idx = np.arange(50, 401, 50) - 1  # t = 0.5 … 4.0 s
    return np.stack([x[idx], y[idx], heading[idx]], axis=-1)


def all_scores(caches: tuple[MetricCache, MetricCache, MetricCache], poses: np.ndarray) -> dict:
    """v1 metrics + PDMS, v2 metrics + pdm_score, EC and EPDMS (predecessor: the v2 prev cache
    scoring the same local trajectory)."""
    v1_cache, v2_cache, v2_prev = caches
    v1 = score_v1(v1_cache, poses)
    v2 = score_v2(v2_cache, poses)
    ec, final = epdms(v2, score_v2(v2_prev, poses))
    return {
        **{f"v1/{k}": v for k, v in v1.metrics.items()},
        "v1/score": v1.score,
        **{f"v2/{k}": v for k, v in v2.metrics.items()},
        "v2/score": v2.score,
        "v2/two_frame_extended_comfort": ec,
        "v2/epdms": final,
    }


@SETTINGS
@given(index=st.integers(0, NUM_SCENES - 1), poses=smooth_trajectories())
def test_sub_scores_lie_in_their_allowed_sets(index: int, poses: np.ndarray) -> None:
    caches = (golden_cache("v1", index), golden_cache("v2", index), golden_cache("v2", index, True))
    scores = all_scores(caches, poses)
    for key, allowed in ALLOWED_V1.items():
        assert scores[f"v1/{key}"] in allowed, key
    for key, allowed in ALLOWED_V2.items():
        assert scores[f"v2/{key}"] in allowed, key
    assert scores["v2/two_frame_extended_comfort"] in {0.0, 1.0}
    for key in ("v1/ego_progress", "v2/ego_progress", "v1/score", "v2/score", "v2/epdms"):
        assert 0.0 <= scores[key] <= 1.0, key
    # the multipliers gate the score (navsim.md §3.13, §4.1)
    if scores["v1/no_at_fault_collisions"] * scores["v1/drivable_area_compliance"] == 0:
        assert scores["v1/score"] == 0.0
    if scores["v2/multiplicative_metrics_prod"] == 0:
        assert scores["v2/score"] == 0.0 and scores["v2/epdms"] == 0.0


# ---- rigid transforms ----------------------------------------------------------------------
def _wrap(angle: np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(angle), np.cos(angle))


def transform_cache(cache: MetricCache, theta: float, target: np.ndarray) -> MetricCache:
    """Rotate every global coordinate by ``theta`` about the ego's rear axle and move the rear
    axle to ``target``. Velocities and accelerations are in the ego frame: unchanged."""
    origin = cache.ego_state[[X, Y]].copy()
    rotation = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])

    def points(p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, dtype=float)
        return (p - origin) @ rotation.T + target

    def states(s: np.ndarray | None) -> np.ndarray | None:
        if s is None:
            return None
        out = np.array(s, dtype=float, copy=True)
        out[..., [X, Y]] = points(out[..., [X, Y]])
        out[..., HEADING] = _wrap(out[..., HEADING] + theta)
        return out

    obs = cache.observation
    observation = Observation(
        tokens=list(obs.tokens),
        types=list(obs.types),
        is_agent=obs.is_agent.copy(),
        first_heading=_wrap(obs.first_heading + theta),
        first_speed=obs.first_speed.copy(),
        steps=[(ids.copy(), points(corners)) for ids, corners in obs.steps],
        red_lights=[(list(tok), [points(p) for p in polys]) for tok, polys in obs.red_lights],
    )
    centerline = np.array(cache.centerline, dtype=float, copy=True)
    centerline[:, :2] = points(centerline[:, :2])
    centerline[:, 2] += theta  # the centerline heading is unwrapped
    return replace(
        cache,
        ego_state=states(cache.ego_state),
        observation=observation,
        map_polygons=[points(p) for p in cache.map_polygons],
        centerline=centerline,
        pdm_states=states(cache.pdm_states),
        past_states=states(cache.past_states),
    )


TARGETS = st.one_of(
    st.tuples(st.floats(-200.0, 200.0), st.floats(-200.0, 200.0)),  # near the origin
    st.tuples(st.floats(1.6e5, 8.4e5), st.floats(0.0, 9.3e6)),  # UTM-like eastings / northings
    st.sampled_from([(5e5, 5e6), (-5e5, -5e6), (833_978.5, 9_329_005.2)]),
)


@SETTINGS
@given(
    index=st.integers(0, NUM_SCENES - 1),
    poses=smooth_trajectories(),
    theta=st.floats(-math.pi, math.pi),
    target=TARGETS,
)
def test_scores_are_invariant_to_a_rigid_transform(
    index: int, poses: np.ndarray, theta: float, target: tuple[float, float]
) -> None:
    caches = (golden_cache("v1", index), golden_cache("v2", index), golden_cache("v2", index, True))
    # the predecessor frame keeps its pose relative to the current frame: same transform
    origin = caches[1].ego_state[[X, Y]]
    moved = []
    for cache in caches:
        shift = cache.ego_state[[X, Y]] - origin
        rotation = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
        moved.append(transform_cache(cache, theta, np.asarray(target) + rotation @ shift))
    before = all_scores(caches, poses)
    after = all_scores(tuple(moved), poses)
    assert before.keys() == after.keys()
    for key, value in before.items():
        if key.endswith(("score", "epdms", "ego_progress")):
            assert abs(after[key] - value) <= 1e-6, (key, value, after[key])
        else:
            assert after[key] == value, (key, value, after[key])
