"""Fast PDM scorer: many scenes at once, the same answers as the reference path.

:func:`score_batch` returns, for every (metric cache, trajectory) pair, the
:class:`~drift.scoring.reference.pdm_score.Result` that :func:`~drift.scoring.reference.pdm_score.score_v1` /
:func:`~drift.scoring.reference.pdm_score.score_v2` return, computed for the whole batch together:

- one simulation for every proposal of every scene (:mod:`drift.scoring.fast.sim`; PDM-Closed and
  the human filter are simulated once per distinct cache, identical inputs once per call);
- geometry as batched shapely 2 predicates (:mod:`drift.scoring.fast.geom`): axis-aligned box
  filters in numpy (per track and proposal, then per step; per map polygon and proposal, then
  per step and point) find every candidate of the whole batch, and one vectorised GEOS call per
  kind of test (``intersects``, ``contains_xy``, ``distance``, ``line_locate_point``) decides
  them: the same predicates on the same coordinates as the reference path;
- the map areas (navsim.md §3.6) are computed only where a metric reads them: drivable-area
  corners and route-lane centres at every step, MULTIPLE_LANES and the rear axle in an
  intersection only at the (proposal, step) of an NC or TTC hit;
- NC and TTC keep NAVSIM's sequential ignore-list semantics (navsim.md §3.7, §3.10): every
  candidate hit is classified in numpy and the ignore lists are replayed in a loop over the hits
  only;
- DDC's windows, LK's counter, EP and the aggregation are numpy over the batch, written to give
  bit-identical floats (DDC's sums follow numpy's pairwise summation of the reference's slices);
- comfort and history comfort filter all agents together (:mod:`drift.scoring.fast.comfort`);
  the rare proposal whose value sits at a bound within rounding noise is recomputed exactly as
  the reference does; :func:`epdms_batch` does the same for the two-frame EC.

With ``solver="pinv"`` (default) the simulated states are bit-identical to the reference path
and every metric is equal; ``solver="solve"`` (batched LU instead of 40×40 SVDs) is faster and
leaves the states within ~1e-12 of the reference (no metric changed in the tests). The 0 / 0.5 /
1 metrics are equal, EP and the scores equal to the last bit in every test; the design only
relies on that for comfort and the nuPlan relative angle, where values within 1e-9 of a bound are
recomputed the reference's way (both clip its dot product to [−1, 1], navsim.md §3.7).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import shapely

from drift.scoring.aggregate import (
    ep_v1,
    ep_v2,
    epdms_score,
    human_filter,
    multiplicative_prod,
    v1_score,
    v2_multiplier,
)
from drift.scoring.constants import VX, VY
from drift.scoring.ego import ego_centres, ego_corners
from drift.scoring.fast.comfort import extended_comfort_batch
from drift.scoring.fast.geom import boxes, build_maps, centerlines, csr, observation_boxes
from drift.scoring.fast.metrics import (
    Fallback,
    comfort_v1_batch,
    ddc_batch,
    ego_areas,
    history_comfort_batch,
    lane_keeping_batch,
    nc_candidates,
    resolve_nc,
    resolve_ttc,
    traffic_lights,
    ttc_candidates,
)
from drift.scoring.fast.plan import REF, Plan, plan_requests, simulate_plans
from drift.scoring.keys import V1_KEYS, V2_FILTERED
from drift.scoring.metric_cache import MetricCache
from drift.scoring.reference.comfort import extended_comfort
from drift.scoring.reference.pdm_score import (
    V1_TTC_LAST_STEP,
    V2_TTC_LAST_STEP,
    Result,
    check_poses,
)

DEFAULT_CHUNK = 256  # requests per internal batch (bounds memory; larger gains little)


def evaluate_plan(plan: Plan, states: np.ndarray) -> list[Result]:
    """Every metric of every proposal of the plan from its simulated states (P, 41, 11), then
    the shared aggregation (:mod:`drift.scoring.aggregate`) per request."""
    v2 = plan.version == "v2"
    scenes = plan.scenes
    P, T = states.shape[:2]
    role, pscene = plan.prop_role, plan.prop_scene
    corners = ego_corners(states)  # (P, T, 4, 2)
    centres = ego_centres(states)  # (P, T, 2)
    ego_box = boxes(corners)  # (P, T, 4)
    speed = np.hypot(states[..., VX], states[..., VY])  # (P, T)
    observations = [c.observation for c in scenes]
    obs = observation_boxes(observations, np.stack([c.ego_state for c in scenes]), v2)
    _, scene_start, scene_count = csr(pscene, len(scenes))  # proposals are grouped by scene
    nc_p, nc_t, nc_b = nc_candidates(obs, corners, ego_box, pscene)
    last = V2_TTC_LAST_STEP if v2 else V1_TTC_LAST_STEP
    tt_p, tt_t, tt_k, tt_b = ttc_candidates(
        obs, states, speed, corners, ego_box, role, pscene, last
    )
    hit_pt = np.unique(np.concatenate([nc_p * T + nc_t, tt_p * T + tt_t]))
    areas = ego_areas(build_maps(scenes), states, corners, centres, role, pscene, v2, hit_pt)
    non_drivable, ml_pt = areas.non_drivable, areas.multiple_lanes

    # ---- NC (navsim.md §3.7)
    nc, collision_idx = resolve_nc(
        observations, obs, states, corners, speed, non_drivable, ml_pt, nc_p, nc_t, nc_b, P
    )
    # ---- TTC (navsim.md §3.10)
    ttc, ttc_idx = resolve_ttc(
        obs, states, non_drivable, ml_pt, areas.rear_in_box, tt_p, tt_t, tt_k, tt_b, P
    )
    ttc[role == REF] = np.nan  # not computed for PDM-Closed (never read)
    dac = (~non_drivable.any(axis=1)).astype(float)
    # ---- DDC (navsim.md §3.9, §4.1)
    step_len = np.linalg.norm(np.diff(centres, axis=1), axis=-1)
    d = np.concatenate([np.zeros((P, 1)), step_len], axis=1)
    d = np.where(areas.oncoming, d, 0.0)
    if v2:
        d = np.where(areas.centre_in_box, 0.0, d)
    ddc = np.full(P, np.nan)
    ddc[areas.onc_props] = ddc_batch(d[areas.onc_props])
    # ---- progress (navsim.md §3.11)
    lines = centerlines(scenes)
    start_end = shapely.points(centres[:, [0, -1]].reshape(-1, 2))
    projected = shapely.line_locate_point(np.repeat(lines[pscene], 2), start_end).reshape(P, 2)
    raw = np.maximum(0.0, projected[:, 1] - projected[:, 0])

    agents = plan.request_prop
    if not v2:
        comfort_values = comfort_v1_batch(plan, states, agents)
        return _aggregate_v1(
            plan, nc, dac, ddc, ttc, raw, comfort_values, collision_idx, ttc_idx, states
        )
    # ---- TLC (navsim.md §4.1)
    tlc = traffic_lights(observations, ego_box, corners, scene_start, scene_count, T)
    # ---- LK (navsim.md §4.1): agents and human
    lk = np.full(P, np.nan)
    lk_props = np.flatnonzero(role != REF)
    lk[lk_props] = lane_keeping_batch(
        lines, pscene[lk_props], centres[lk_props], areas.centre_in_box[lk_props]
    )
    hc = history_comfort_batch(plan, states, agents)
    return _aggregate_v2(plan, nc, dac, ddc, tlc, ttc, lk, raw, hc, collision_idx, ttc_idx, states)


# ---- aggregation (navsim.md §3.13, §4.1–4.3) ---------------------------------------------------------
def _aggregate_v1(
    plan: Plan,
    nc: np.ndarray,
    dac: np.ndarray,
    ddc: np.ndarray,
    ttc: np.ndarray,
    raw: np.ndarray,
    comfort_values: np.ndarray,
    collision_idx: np.ndarray,
    ttc_idx: np.ndarray,
    states: np.ndarray,
) -> list[Result]:
    a = plan.request_prop
    ref = plan.ref_prop[plan.prop_scene[a]]
    multiplier_a, multiplier_r = nc[a] * dac[a], nc[ref] * dac[ref]
    masked_a, masked_r = raw[a] * multiplier_a, raw[ref] * multiplier_r
    ep = ep_v1(masked_a, np.maximum(masked_r, masked_a), multiplier_a)
    columns = {
        "no_at_fault_collisions": nc[a],
        "drivable_area_compliance": dac[a],
        "driving_direction_compliance": ddc[a],
        "ego_progress": ep,
        "time_to_collision_within_bound": ttc[a],
        "comfort": comfort_values,
    }
    score = v1_score(columns)
    results = []
    for r, p in enumerate(a):
        results.append(
            Result(
                {k: float(columns[k][r]) for k in V1_KEYS},
                float(score[r]),
                states[p].copy(),
                float(raw[p]),
                int(collision_idx[p]),
                int(ttc_idx[p]),
            )
        )
    return results


def _aggregate_v2(
    plan: Plan,
    nc: np.ndarray,
    dac: np.ndarray,
    ddc: np.ndarray,
    tlc: np.ndarray,
    ttc: np.ndarray,
    lk: np.ndarray,
    raw: np.ndarray,
    hc: np.ndarray,
    collision_idx: np.ndarray,
    ttc_idx: np.ndarray,
    states: np.ndarray,
) -> list[Result]:
    multiplier = v2_multiplier(
        {
            "no_at_fault_collisions": nc,
            "drivable_area_compliance": dac,
            "driving_direction_compliance": ddc,
            "traffic_light_compliance": tlc,
        }
    )

    def ep_of(props: np.ndarray, best: np.ndarray) -> np.ndarray:
        return ep_v2(raw[props], best)

    a = plan.request_prop
    ref = plan.ref_prop[plan.prop_scene[a]]
    best = np.maximum(raw[ref] * multiplier[ref], raw[a] * multiplier[a])
    columns = {
        "no_at_fault_collisions": nc[a],
        "drivable_area_compliance": dac[a],
        "driving_direction_compliance": ddc[a],
        "traffic_light_compliance": tlc[a],
        "ego_progress": ep_of(a, best),
        "time_to_collision_within_bound": ttc[a],
        "lane_keeping": lk[a],
        "history_comfort": hc,
    }
    human = plan.human_prop[plan.prop_scene[a]]
    has_human = human >= 0
    h = np.where(has_human, human, 0)
    human_columns = {
        "no_at_fault_collisions": nc[h],
        "drivable_area_compliance": dac[h],
        "driving_direction_compliance": ddc[h],
        "traffic_light_compliance": tlc[h],
        "ego_progress": ep_of(h, raw[h] * multiplier[h]),
        "time_to_collision_within_bound": ttc[h],
        "lane_keeping": lk[h],
        "history_comfort": np.ones(len(a)),  # the human is scored without history
    }
    results = []
    for r, p in enumerate(a):
        metrics = {k: float(columns[k][r]) for k in V2_FILTERED}
        pdm_score = epdms_score(metrics, math.nan)  # before the human filter (navsim.md §4.1)
        if has_human[r]:
            human_filter(metrics, {k: human_columns[k][r] for k in V2_FILTERED})
        result = Result(
            metrics,
            pdm_score,
            states[p].copy(),
            float(raw[p]),
            int(collision_idx[p]),
            int(ttc_idx[p]),
        )
        result.metrics["multiplicative_metrics_prod"] = multiplicative_prod(metrics)
        results.append(result)
    return results


# ---- public API ------------------------------------------------------------------------------------------
def _reference(
    caches: Sequence[MetricCache], poses: np.ndarray, version: str, human_filter: bool
) -> list[Result]:
    from drift.scoring.reference.pdm_score import score_v1, score_v2

    if version == "v1":
        return [score_v1(c, p) for c, p in zip(caches, poses, strict=True)]
    return [score_v2(c, p, human_filter) for c, p in zip(caches, poses, strict=True)]


def score_batch(
    caches: Sequence[MetricCache],
    poses_local: np.ndarray,
    version: str,
    human_filter: bool = True,
    solver: str = "pinv",
    chunk: int = DEFAULT_CHUNK,
) -> list[Result]:
    """Score trajectory r on caches[r] for every r, exactly as ``score_v1`` / ``score_v2``.

    caches: R metric caches (repeats allowed: PDM-Closed and the human are simulated once per
    distinct object); poses_local (R, 8, 3) local rear-axle poses at 0.5 … 4.0 s; version "v1"
    or "v2"; human_filter as in ``score_v2``; solver "pinv" (bit-identical simulation) or
    "solve" (faster); chunk: requests per internal batch. Returns R Results, the same fields as
    the reference path (v2 without EC: see :func:`drift.scoring.reference.pdm_score.epdms`).
    """
    return score_versions({version: (caches, poses_local)}, human_filter, solver, chunk)[version]


def score_versions(
    requests: dict[str, tuple[Sequence[MetricCache], np.ndarray]],
    human_filter: bool = True,
    solver: str = "pinv",
    chunk: int = DEFAULT_CHUNK,
) -> dict[str, list[Result]]:
    """Several versions at once, e.g. {"v1": (caches_v1, poses), "v2": (caches_v2, poses)} ->
    {"v1": [Result], "v2": [Result]}: inside each chunk, proposals with identical simulator inputs
    (the agent's, PDM-Closed's, across versions) are simulated once."""
    for version in requests:
        if version not in ("v1", "v2"):
            raise ValueError(f"unknown version {version!r} (expected 'v1' or 'v2')")
    prepared = {}
    for version, (caches, poses) in requests.items():
        caches = list(caches)
        poses = np.asarray(poses, dtype=np.float64)
        if len(poses) != len(caches):
            raise ValueError(f"{version}: {len(caches)} caches but {len(poses)} trajectories")
        check_poses([c.token for c in caches], poses)
        prepared[version] = (caches, poses.reshape(len(caches), -1, 3) if len(caches) else poses)
    out: dict[str, list[Result]] = {v: [] for v in prepared}
    longest = max((len(c) for c, _ in prepared.values()), default=0)
    step = max(1, int(chunk))
    for lo in range(0, longest, step):
        part = {
            v: (c[lo : lo + step], p[lo : lo + step])
            for v, (c, p) in prepared.items()
            if len(c) > lo
        }
        for version, results in _score_chunk(part, human_filter, solver).items():
            out[version].extend(results)
    return out


def _score_chunk(
    requests: dict[str, tuple[list[MetricCache], np.ndarray]], human_filter: bool, solver: str
) -> dict[str, list[Result]]:
    plans = [plan_requests(c, p, v, human_filter) for v, (c, p) in requests.items()]
    states = simulate_plans(plans, solver)
    out = {}
    for plan, sim, (version, (caches, poses)) in zip(plans, states, requests.items(), strict=True):
        try:
            out[version] = evaluate_plan(plan, sim)
        except Fallback:  # not expected from NAVSIM data; the reference path is exact
            out[version] = _reference(caches, poses, version, human_filter)
    return out


def epdms_batch(
    results: Sequence[Result], predecessors: Sequence[Result | None]
) -> list[tuple[float, float]]:
    """:func:`drift.scoring.reference.pdm_score.epdms` of many v2 results at once: (EC, final EPDMS) of
    each result given its predecessor's result (None: EC = NaN, its weight dropped)."""
    if len(results) != len(predecessors):
        raise ValueError(f"{len(results)} results but {len(predecessors)} predecessors")
    ec = np.full(len(results), np.nan)
    pairs = [i for i, p in enumerate(predecessors) if p is not None]
    shapes = {results[i].simulated.shape for i in pairs} | {
        predecessors[i].simulated.shape for i in pairs
    }
    if pairs and len(shapes) == 1:
        current = np.stack([results[i].simulated for i in pairs])
        previous = np.stack([predecessors[i].simulated for i in pairs])
        values, uncertain = extended_comfort_batch(current, previous)
        for j in np.flatnonzero(uncertain):  # within rounding noise of a threshold
            values[j] = extended_comfort(current[j], previous[j])
        ec[pairs] = values
    else:
        for i in pairs:
            ec[i] = extended_comfort(results[i].simulated, predecessors[i].simulated)
    return [(float(e), epdms_score(r.metrics, float(e))) for e, r in zip(ec, results, strict=True)]


__all__ = ["epdms_batch", "score_batch", "score_versions"]
