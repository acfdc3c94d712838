"""Fast PDM scorer: many scenes at once, the same answers as the reference path.

:func:`score_batch` returns, for every (metric cache, trajectory) pair, the
:class:`~drift.scoring.reference.pdm_score.Result` that :func:`~drift.scoring.reference.pdm_score.score_v1` /
:func:`~drift.scoring.reference.pdm_score.score_v2` return, computed for the whole batch together:

- one simulation for every proposal of every scene (:mod:`drift.scoring.fast.sim`; PDM-Closed and
  the human filter are simulated once per distinct cache, identical inputs once per call);
- the v2 human filter in two phases: PDM-Closed and the agents first, then the human only of the
  scenes where an agent fails a metric the human could fail (navsim.md §4.2: the filter turns a
  metric the human fails into 1, and a 1 stays 1), so most scenes of a good agent never
  simulate or score their human;
- one map pass per call (:func:`~drift.scoring.fast.geom.shared_maps`): the map crops of the v1
  and v2 caches of a scene, and of the windows of one ego run, are the same arrays and are
  indexed and turned into GEOS polygons once; the drivable-area test of a proposal the v1 and v2
  plans share (the agent, most PDM-Closed references) runs once;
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

Over 400 lines because the metric pass, the two aggregations and the phases of one call share the
per-proposal columns and read in the reference's order; split, each would pass them across
modules.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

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
from drift.scoring.constants import NUM_PROPOSAL_STATES, VX, VY
from drift.scoring.ego import ego_centres, ego_corners
from drift.scoring.fast.comfort import extended_comfort_batch
from drift.scoring.fast.geom import (
    Boxes,
    Maps,
    boxes,
    build_maps,
    centerlines,
    csr,
    observation_boxes,
    shared_maps,
)
from drift.scoring.fast.metrics import (
    Fallback,
    comfort_v1_batch,
    ddc_batch,
    ego_areas,
    history_comfort_batch,
    lane_keeping_batch,
    nc_candidates,
    non_drivable_steps,
    resolve_nc,
    resolve_ttc,
    traffic_lights,
    ttc_candidates,
)
from drift.scoring.fast.plan import HUMAN, REF, Plan, plan_requests, simulate_plans, subplan
from drift.scoring.keys import V1_KEYS, V2_FILTERED
from drift.scoring.metric_cache import MetricCache, Observation
from drift.scoring.reference.comfort import extended_comfort
from drift.scoring.reference.pdm_score import (
    V1_TTC_LAST_STEP,
    V2_TTC_LAST_STEP,
    Result,
    check_poses,
)

DEFAULT_CHUNK = 256  # requests per internal batch (bounds memory; larger gains little)


@dataclass
class Columns:
    """The metrics of one plan: per proposal (P,) unless noted."""

    nc: np.ndarray
    dac: np.ndarray
    ddc: np.ndarray
    ttc: np.ndarray
    raw: np.ndarray  # progress along the centerline, m
    collision_idx: np.ndarray
    ttc_idx: np.ndarray
    comfort: np.ndarray  # (R,) per request: v1 comfort, v2 history comfort
    tlc: np.ndarray | None = None  # v2
    lk: np.ndarray | None = None  # v2


def evaluate_plan(plan: Plan, states: np.ndarray) -> list[Result]:
    """Every metric of every proposal of the plan from its simulated states (P, 41, 11), then
    the shared aggregation (:mod:`drift.scoring.aggregate`) per request."""
    return _aggregate(plan, plan_columns(plan, states), states)


@dataclass
class SceneData:
    """What the metrics read of a plan's scenes, whatever its proposals: observation boxes,
    centerlines and the map pass (shared by the phases that score the same scenes)."""

    observations: list[Observation]
    obs: Boxes
    lines: np.ndarray
    maps: Maps
    map_rows: np.ndarray  # (U,) row of each scene in maps


def scene_data(
    scenes: list[MetricCache],
    version: str,
    maps: Maps | None = None,
    map_rows: np.ndarray | None = None,
) -> SceneData:
    """:class:`SceneData` of a plan's scenes; maps / map_rows: a
    :func:`~drift.scoring.fast.geom.shared_maps` pass and the row of each scene in it (default:
    the scenes' own)."""
    if maps is None or map_rows is None:
        maps, map_rows = build_maps(scenes), np.arange(len(scenes))
    observations = [c.observation for c in scenes]
    ego = np.stack([c.ego_state for c in scenes])
    obs = observation_boxes(observations, ego, version == "v2")
    return SceneData(observations, obs, centerlines(scenes), maps, map_rows)


def plan_columns(
    plan: Plan,
    states: np.ndarray,
    data: SceneData | None = None,
    non_drivable: np.ndarray | None = None,
) -> Columns:
    """Every metric of every proposal of the plan (navsim.md §3.6–3.12, §4.1); data: its scenes'
    :func:`scene_data` (default: computed here); non_drivable (P, T): the proposals'
    :func:`~drift.scoring.fast.metrics.non_drivable_steps` when already known."""
    v2 = plan.version == "v2"
    scenes = plan.scenes
    P, T = states.shape[:2]
    role, pscene = plan.prop_role, plan.prop_scene
    data = scene_data(scenes, plan.version) if data is None else data
    maps, map_rows, observations, obs = data.maps, data.map_rows, data.observations, data.obs
    corners = ego_corners(states)  # (P, T, 4, 2)
    centres = ego_centres(states)  # (P, T, 2)
    ego_box = boxes(corners)  # (P, T, 4)
    speed = np.hypot(states[..., VX], states[..., VY])  # (P, T)
    _, scene_start, scene_count = csr(pscene, len(scenes))  # proposals are grouped by scene
    nc_p, nc_t, nc_b = nc_candidates(obs, corners, ego_box, pscene)
    last = V2_TTC_LAST_STEP if v2 else V1_TTC_LAST_STEP
    tt_p, tt_t, tt_k, tt_b = ttc_candidates(
        obs, states, speed, corners, ego_box, role, pscene, last
    )
    hit_pt = np.unique(np.concatenate([nc_p * T + nc_t, tt_p * T + tt_t]))
    areas = ego_areas(
        maps, states, corners, centres, role, map_rows[pscene], v2, hit_pt, non_drivable
    )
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
    lines = data.lines
    start_end = shapely.points(centres[:, [0, -1]].reshape(-1, 2))
    projected = shapely.line_locate_point(np.repeat(lines[pscene], 2), start_end).reshape(P, 2)
    raw = np.maximum(0.0, projected[:, 1] - projected[:, 0])

    agents = plan.request_prop
    if not v2:
        comfort_values = comfort_v1_batch(plan, states, agents) if len(agents) else np.ones(0)
        return Columns(nc, dac, ddc, ttc, raw, collision_idx, ttc_idx, comfort_values)
    # ---- TLC (navsim.md §4.1)
    tlc = traffic_lights(observations, ego_box, corners, scene_start, scene_count, T)
    # ---- LK (navsim.md §4.1): agents and human
    lk = np.full(P, np.nan)
    lk_props = np.flatnonzero(role != REF)
    lk[lk_props] = lane_keeping_batch(
        lines, pscene[lk_props], centres[lk_props], areas.centre_in_box[lk_props]
    )
    hc = history_comfort_batch(plan, states, agents) if len(agents) else np.ones(0)
    return Columns(nc, dac, ddc, ttc, raw, collision_idx, ttc_idx, hc, tlc, lk)


# ---- aggregation (navsim.md §3.13, §4.1–4.3) ---------------------------------------------------------
def _aggregate(plan: Plan, c: Columns, states: np.ndarray) -> list[Result]:
    return (_aggregate_v2 if plan.version == "v2" else _aggregate_v1)(plan, c, states)


def _aggregate_v1(plan: Plan, c: Columns, states: np.ndarray) -> list[Result]:
    nc, dac, raw = c.nc, c.dac, c.raw
    a = plan.request_prop
    ref = plan.ref_prop[plan.prop_scene[a]]
    multiplier_a, multiplier_r = nc[a] * dac[a], nc[ref] * dac[ref]
    masked_a, masked_r = raw[a] * multiplier_a, raw[ref] * multiplier_r
    ep = ep_v1(masked_a, np.maximum(masked_r, masked_a), multiplier_a)
    columns = {
        "no_at_fault_collisions": nc[a],
        "drivable_area_compliance": dac[a],
        "driving_direction_compliance": c.ddc[a],
        "ego_progress": ep,
        "time_to_collision_within_bound": c.ttc[a],
        "comfort": c.comfort,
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
                int(c.collision_idx[p]),
                int(c.ttc_idx[p]),
            )
        )
    return results


def _aggregate_v2(plan: Plan, c: Columns, states: np.ndarray) -> list[Result]:
    if c.tlc is None or c.lk is None:
        raise ValueError("v2 aggregation needs the TLC and LK columns")
    raw = c.raw
    per_proposal = {
        "no_at_fault_collisions": c.nc,
        "drivable_area_compliance": c.dac,
        "driving_direction_compliance": c.ddc,
        "traffic_light_compliance": c.tlc,
        "time_to_collision_within_bound": c.ttc,
        "lane_keeping": c.lk,
    }
    multiplier = v2_multiplier(per_proposal)

    def ep_of(props: np.ndarray, best: np.ndarray) -> np.ndarray:
        return ep_v2(raw[props], best)

    a = plan.request_prop
    ref = plan.ref_prop[plan.prop_scene[a]]
    best = np.maximum(raw[ref] * multiplier[ref], raw[a] * multiplier[a])
    columns = {k: v[a] for k, v in per_proposal.items()}
    columns.update({"ego_progress": ep_of(a, best), "history_comfort": c.comfort})
    human = plan.human_prop[plan.prop_scene[a]]
    has_human = human >= 0
    h = np.where(has_human, human, 0)
    human_columns = {k: v[h] for k, v in per_proposal.items()}
    human_columns.update(
        {
            "ego_progress": ep_of(h, raw[h] * multiplier[h]),
            "history_comfort": np.ones(len(a)),  # the human is scored without history
        }
    )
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
            int(c.collision_idx[p]),
            int(c.ttc_idx[p]),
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
    maps, map_rows = shared_maps([p.scenes for p in plans])
    data = [scene_data(p.scenes, p.version, maps, r) for p, r in zip(plans, map_rows, strict=True)]
    # phase 1: PDM-Closed and the agents of every plan; the humans only where they can matter
    mains = [subplan(p, np.flatnonzero(p.prop_role != HUMAN))[0] for p in plans]
    memo: dict[bytes, np.ndarray] = {}
    states = simulate_plans(mains, solver, memo)
    # one version: nothing to share, the drivable test runs inside plan_columns
    drivable = _shared_drivable(mains, states, data) if len(mains) > 1 else [None]
    out = {}
    for plan, main, sim, shared, outside, (version, (caches, poses)) in zip(
        plans, mains, states, data, drivable, requests.items(), strict=True
    ):
        try:
            columns = plan_columns(main, sim, shared, outside)
            if len(main.prop_role) != len(plan.prop_role):
                plan, columns, sim = _with_humans(plan, main, columns, sim, shared, solver, memo)
            out[version] = _aggregate(plan, columns, sim)
        except Fallback:  # not expected from NAVSIM data; the reference path is exact
            out[version] = _reference(caches, poses, version, human_filter)
    return out


def _shared_drivable(
    plans: Sequence[Plan], states: Sequence[np.ndarray], data: Sequence[SceneData]
) -> list[np.ndarray]:
    """Per plan (P, T) non-drivable steps, each distinct (simulator input, map crop) once: the
    agent (and most PDM-Closed references) of a v1 plan is the v2 plan's (the key is
    :func:`~drift.scoring.fast.plan.simulate_plans`'s: equal keys, equal states)."""
    index: dict[tuple[bytes, int], int] = {}
    first: list[tuple[int, int]] = []
    owners = []
    for i, (plan, shared) in enumerate(zip(plans, data, strict=True)):
        rows = shared.map_rows[plan.prop_scene]
        own = np.empty(len(rows), dtype=np.int64)
        for p in range(len(rows)):
            key = (plan.inputs[p, :, :3].tobytes() + plan.initial[p].tobytes(), int(rows[p]))
            j = index.setdefault(key, len(first))
            if j == len(first):
                first.append((i, p))
            own[p] = j
        owners.append(own)
    if not first:
        return [np.zeros((0, NUM_PROPOSAL_STATES), dtype=bool) for _ in plans]
    distinct = np.stack([states[i][p] for i, p in first])
    rows = np.array([data[i].map_rows[plans[i].prop_scene[p]] for i, p in first])
    outside = non_drivable_steps(data[0].maps, rows, ego_corners(distinct))
    return [outside[own] for own in owners]


def _with_humans(
    plan: Plan,
    main: Plan,
    columns: Columns,
    states: np.ndarray,
    data: SceneData,
    solver: str,
    memo: dict[bytes, np.ndarray],
) -> tuple[Plan, Columns, np.ndarray]:
    """The v2 human filter's second phase: simulate and score the human of a scene only where an
    agent of it fails a metric the human can fail (the filter sets a metric the human fails to 1,
    navsim.md §4.2: a 1 stays 1). The human's EP is never 0 (its best is its own masked progress,
    at most its raw progress) and its HC is 1, so neither is looked at. -> the plan with the
    unscored humans dropped, its columns and states (P, …) in the plan's indexing."""
    a = main.request_prop
    fails = np.zeros(len(a), dtype=bool)
    for values in (columns.nc, columns.dac, columns.ddc, columns.tlc, columns.ttc, columns.lk):
        fails |= values[a] != 1.0
    need = np.zeros(len(plan.scenes), dtype=bool)
    need[main.prop_scene[a][fails]] = True  # main keeps every scene, in order
    need &= plan.human_prop >= 0
    kept = np.flatnonzero(plan.prop_role != HUMAN)
    humans = plan.human_prop[need]
    P = len(plan.prop_role)
    full_states = np.zeros((P, *states.shape[1:]))
    full_states[kept] = states
    merged = {}
    for name in ("nc", "dac", "ddc", "ttc", "raw", "collision_idx", "ttc_idx", "tlc", "lk"):
        values = getattr(columns, name)
        fill = -1 if values.dtype.kind == "i" else np.nan
        merged[name] = np.full(P, fill, dtype=values.dtype)
        merged[name][kept] = values
    if len(humans):
        part, _ = subplan(plan, humans, keep_scenes=True)
        sim = simulate_plans([part], solver, memo)[0]
        human = plan_columns(part, sim, data)
        full_states[humans] = sim
        for name in merged:
            merged[name][humans] = getattr(human, name)
    plan = replace(plan, human_prop=np.where(need, plan.human_prop, -1))
    return plan, Columns(**merged, comfort=columns.comfort), full_states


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
