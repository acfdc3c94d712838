"""Score one agent trajectory on one scene: NAVSIM v1 PDMS and v2 EPDMS (navsim.md §3.1, §4).

The agent is always co-scored with the cached PDM-Closed trajectory (proposal 0), which only
serves to normalise ego progress (navsim.md §3.1 step 5 and §7 item 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from drift.errors import DriftError
from drift.scoring.aggregate import (
    ep_v1,
    ep_v2,
    epdms_score,
    multiplicative_prod,
    v1_score,
    v2_multiplier,
    v2_proposal_scores,
)
from drift.scoring.aggregate import human_filter as apply_human_filter
from drift.scoring.constants import HEADING, X, Y
from drift.scoring.ego import ego_centres, ego_corners
from drift.scoring.keys import V1_KEYS, V2_FILTERED
from drift.scoring.metric_cache import MetricCache, Observation
from drift.scoring.reference import metrics as M
from drift.scoring.reference.comfort import (
    comfort,
    extended_comfort,
    history_comfort,
    history_states,
)
from drift.scoring.reference.simulation import (
    agent_proposal_states,
    local_to_global_poses,
    reference_proposal_states,
    simulate_proposals,
)

TRAJECTORY_INTERVAL_S = 0.5  # navsim.md §1.4: 8 poses at 0.5 s
V1_TTC_LAST_STEP = 40  # navsim.md §3.10 [v1]
V2_TTC_LAST_STEP = 31  # navsim.md §3.10 [v2]: 40 − 9


@dataclass
class Result:
    """One scored trajectory: NAVSIM's columns, plus what figures and EC need."""

    metrics: dict[str, float]
    # v1: PDMS; v2: the scorer's pdm_score (EC excluded, from before the human filter: not the
    # final EPDMS, which epdms() computes from the filtered metrics, navsim.md §4.1)
    score: float
    simulated: np.ndarray  # (41, 11) the agent's simulated states (EC input)
    raw_progress_m: float = math.nan
    collision_time_idx: int = -1
    ttc_time_idx: int = -1


# the predictions file holds float32 poses (drift/data/predictions.py): every finite value it
# can hold is scored; NaN, inf and float64 values beyond it (whose products overflow to inf)
# have no NAVSIM score: NAVSIM's own scorer raises on them and marks the token failed
# (navsim.md §5.3: valid = False), here they are refused with the token
MAX_POSE_VALUE = float(np.finfo(np.float32).max)


def check_poses(tokens: list[str], poses: np.ndarray) -> None:
    """Refuse (R, 8, 3) trajectories that are not finite float32 values, naming the scene."""
    poses = np.asarray(poses, dtype=np.float64).reshape(len(tokens), -1)
    bad = ~(np.abs(poses) <= MAX_POSE_VALUE).all(axis=1)  # NaN compares False
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise DriftError(
            f"scene {tokens[first]}: the trajectory holds NaN, inf or a value beyond ±3.4e38 "
            f"({int(bad.sum())} of {len(tokens)} trajectories); give finite poses in metres and "
            "radians"
        )


def simulate_trajectory(
    cache: MetricCache, poses_local: np.ndarray, with_reference: bool = True
) -> np.ndarray:
    origin = cache.ego_state[[X, Y, HEADING]]
    poses_global = local_to_global_poses(np.asarray(poses_local, dtype=np.float64), origin)
    agent = agent_proposal_states(
        cache.ego_state, cache.time_us, poses_global, TRAJECTORY_INTERVAL_S
    )
    proposals = [agent]
    if with_reference:
        proposals.insert(
            0, reference_proposal_states(cache.pdm_times_us, cache.pdm_states, cache.time_us)
        )
    return simulate_proposals(np.stack(proposals), cache.ego_state)


def log_replay(observation: Observation, ego_state: np.ndarray) -> Observation:
    """navsim.md §4.6 non-reactive: drop every track whose box meets the ego box at t = 0."""
    from shapely.geometry import Polygon

    ego = Polygon(ego_corners(ego_state[None])[0])
    ids, corners = observation.steps[0]
    removed = {int(i) for i, c in zip(ids, corners, strict=True) if ego.intersects(Polygon(c))}
    if not removed:
        return observation
    steps = []
    for ids, corners in observation.steps:
        keep = np.array([int(i) not in removed for i in ids], dtype=bool)
        steps.append((ids[keep], corners[keep]))
    return replace(observation, steps=steps)


# ---- v1 ---------------------------------------------------------------------------------------
def score_proposals_v1(cache: MetricCache, states: np.ndarray) -> dict[str, np.ndarray]:
    """v1 metrics and PDMS of every simulated proposal (P, 41, 11), EP normalised across them
    (navsim.md §3.6–3.13). PDM-Closed uses it on its 15 proposals, the agent scoring on 2."""
    smap = M.ScoringMap(cache)
    observation = cache.observation
    trees = M.step_trees(observation)
    areas = M.ego_areas(smap, states)
    nc, collision_idx = M.no_at_fault_collisions(observation, trees, states, areas)
    dac = M.drivable_area_compliance(areas)
    ddc = M.driving_direction_compliance(states, areas, None)
    rear_in_box = _rear_in_intersection(smap, states)
    ttc, ttc_idx = M.time_to_collision(
        observation, trees, states, areas, rear_in_box, V1_TTC_LAST_STEP
    )
    raw = M.raw_progress(cache.centerline, states)
    # navsim.md §3.11 [v1]: progress masked by NC·DAC (NC = 0.5 halves it), 5 m threshold
    multiplier = nc * dac
    masked = raw * multiplier
    ep = ep_v1(masked, masked.max(), multiplier)
    out = {
        "no_at_fault_collisions": nc,
        "drivable_area_compliance": dac,
        "driving_direction_compliance": ddc,
        "ego_progress": ep,
        "time_to_collision_within_bound": ttc,
        "comfort": comfort(states, "v1"),
    }
    out["score"] = v1_score(out)  # navsim.md §3.13
    out["raw_progress_m"] = raw
    out["collision_time_idx"] = collision_idx
    out["ttc_time_idx"] = ttc_idx
    out["ego_areas"] = areas
    return out


def score_v1(cache: MetricCache, poses_local: np.ndarray) -> Result:
    """PDMS of an (8, 3) local trajectory (navsim.md §3.1): proposal 1 of [PDM-Closed, agent]."""
    check_poses([cache.token], np.asarray(poses_local)[None])
    states = simulate_trajectory(cache, poses_local)
    out = score_proposals_v1(cache, states)
    metrics = {k: float(out[k][1]) for k in V1_KEYS}
    return Result(
        metrics,
        float(out["score"][1]),
        states[1],
        float(out["raw_progress_m"][1]),
        int(out["collision_time_idx"][1]),
        int(out["ttc_time_idx"][1]),
    )


def _rear_in_intersection(smap: M.ScoringMap, states: np.ndarray) -> np.ndarray:
    P, T = states.shape[:2]
    points = states[..., [X, Y]].reshape(-1, 2)
    return M.points_in_layer(smap, smap.intersection_index, points).reshape(P, T)


def _centre_in_intersection(smap: M.ScoringMap, states: np.ndarray) -> np.ndarray:
    P, T = states.shape[:2]
    return M.points_in_layer(
        smap, smap.intersection_index, ego_centres(states).reshape(-1, 2)
    ).reshape(P, T)


# ---- v2 ---------------------------------------------------------------------------------------
def _v2_shared(
    cache: MetricCache, states: np.ndarray, observation: Observation, smap: M.ScoringMap
) -> dict[str, np.ndarray]:
    """What v2 computes as v1 does: ego areas, NC, raw progress, TTC over steps 0…31."""
    trees = M.step_trees(observation)
    areas = M.ego_areas(smap, states)
    nc, collision_idx = M.no_at_fault_collisions(observation, trees, states, areas)
    rear_in_box = _rear_in_intersection(smap, states)
    ttc, ttc_idx = M.time_to_collision(
        observation, trees, states, areas, rear_in_box, V2_TTC_LAST_STEP
    )
    raw = M.raw_progress(cache.centerline, states)
    return {"areas": areas, "nc": nc, "collision_idx": collision_idx, "ttc": ttc,
            "ttc_idx": ttc_idx, "raw": raw}  # fmt: skip


def _v2_shared_from_v1(v1: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """:func:`_v2_shared` from v1's metrics of the same states on the same observation: ego
    areas, NC and raw progress are v1's; TTC runs the same loop over t, only stopping at 31
    instead of 40 (navsim.md §3.10), so its first violation is v1's when that is ≤ 31."""
    ttc_idx = np.where(v1["ttc_time_idx"] <= V2_TTC_LAST_STEP, v1["ttc_time_idx"], -1)
    return {"areas": v1["ego_areas"], "nc": v1["no_at_fault_collisions"],
            "collision_idx": v1["collision_time_idx"], "ttc": np.where(ttc_idx >= 0, 0.0, 1.0),
            "ttc_idx": ttc_idx, "raw": v1["raw_progress_m"]}  # fmt: skip


def _v2_metrics(
    cache: MetricCache,
    states: np.ndarray,
    observation: Observation,
    with_history: bool,
    v1: dict[str, np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """v2 metrics of every proposal; ``v1``: :func:`score_proposals_v1` of the same states on the
    same cache, whose shared parts are reused instead of recomputed."""
    smap = M.ScoringMap(cache)
    shared = _v2_shared(cache, states, observation, smap) if v1 is None else _v2_shared_from_v1(v1)
    areas = shared["areas"]
    centre_in_box = _centre_in_intersection(smap, states)
    history = None
    if with_history and cache.past_states is not None:
        history = history_states(cache.past_times_us, cache.past_states)
    out = {
        "no_at_fault_collisions": shared["nc"],
        "drivable_area_compliance": M.drivable_area_compliance(areas),
        "driving_direction_compliance": M.driving_direction_compliance(
            states, areas, centre_in_box
        ),
        "traffic_light_compliance": M.traffic_light_compliance(observation, states),
        "time_to_collision_within_bound": shared["ttc"],
        "lane_keeping": M.lane_keeping(cache.centerline, states, centre_in_box),
        "history_comfort": history_comfort(history, states),
        "_raw": shared["raw"],
        "_collision_idx": shared["collision_idx"],
        "_ttc_idx": shared["ttc_idx"],
    }
    # navsim.md §4.3: EP normalised by the best masked progress, raw value not masked, 5 m
    out["ego_progress"] = ep_v2(out["_raw"], (out["_raw"] * v2_multiplier(out)).max())
    return out


def score_proposals_v2(
    cache: MetricCache, states: np.ndarray, v1: dict[str, np.ndarray] | None = None
) -> dict[str, np.ndarray]:
    """v2 metrics and pdm_score of every simulated proposal (P, 41, 11), EP normalised across them:
    how HEAD's PDM-Closed ranks its 15 proposals (navsim.md §3.14 step 7 [v2], §4.1).

    ``AbstractPDMClosedPlanner`` builds ``PDMScorer(proposal_sampling)`` with HEAD's default
    ``PDMScorerConfig`` and ranks by its ``pdm_score`` column: no history (HC = 1), EC left out
    (denominator 14), no human filter, TTC over steps 0…31, TLC on the observation's red lights.
    ``v1``: :func:`score_proposals_v1` of the same states and cache, to reuse (same result)."""
    values = _v2_metrics(cache, states, cache.observation, with_history=False, v1=v1)
    values["score"] = v2_proposal_scores(values)
    return values


def score_v2(cache: MetricCache, poses_local: np.ndarray, human_filter: bool = True) -> Result:
    """v2 sub-metrics (after the human filter) and, as ``score``, the scorer's own pdm_score (EC
    excluded; the final EPDMS is :func:`epdms`).

    pdm_score keeps its value from before the human penalty filter (navsim.md §4.1 / §4.2): the
    filter rewrites the sub-scores, ``multiplicative_metrics_prod`` and ``weighted_metrics`` (so
    the final score) and skips ``pdm_score`` (``skip_columns``), which nothing recomputes."""
    check_poses([cache.token], np.asarray(poses_local)[None])
    states = simulate_trajectory(cache, poses_local)
    observation = log_replay(cache.observation, cache.ego_state)
    values = _v2_metrics(cache, states, observation, with_history=True)
    metrics = {k: float(values[k][1]) for k in V2_FILTERED}
    pdm_score = epdms_score(metrics, math.nan)  # before the filter
    if human_filter and cache.human_trajectory is not None:
        # navsim.md §4.2 (post-fix 359c7f7): the human alone, no history; a human 0 sets the agent's 1
        human_states = simulate_trajectory(cache, cache.human_trajectory, with_reference=False)
        human = _v2_metrics(cache, human_states, observation, with_history=False)
        apply_human_filter(metrics, {k: human[k][0] for k in V2_FILTERED})
    result = Result(
        metrics,
        pdm_score,
        states[1],
        float(values["_raw"][1]),
        int(values["_collision_idx"][1]),
        int(values["_ttc_idx"][1]),
    )
    result.metrics["multiplicative_metrics_prod"] = multiplicative_prod(metrics)
    return result


def epdms(result: Result, predecessor: Result | None) -> tuple[float, float]:
    """(EC, final EPDMS) of a v2 result given its predecessor's result (None: EC = NaN)."""
    ec = (
        math.nan
        if predecessor is None
        else float(extended_comfort(result.simulated, predecessor.simulated))
    )
    return ec, epdms_score(result.metrics, ec)
