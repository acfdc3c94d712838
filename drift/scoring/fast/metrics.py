"""Metric kernels of the fast scorer: candidate search, NC / TTC resolution, DDC, LK, TLC and
comfort over every proposal of a batch (navsim.md §3.6–3.12, §4.1), each the batched form of a
:mod:`drift.scoring.reference.metrics` / :mod:`drift.scoring.reference.comfort` function.

Why over 400 lines: every metric kernel sits next to the others in the order the reference
computes them, so each batched form can be read against its one :mod:`~drift.scoring.reference`
counterpart; the pieces share the candidate arrays and would only pass them across modules.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from drift.scoring.constants import (
    ANGULAR_ACCELERATION,
    ANGULAR_VELOCITY,
    HEADING,
    STEERING_RATE,
    X,
    Y,
)
from drift.scoring.fast.comfort import comfort_batch
from drift.scoring.fast.geom import (
    K_DRIVABLE,
    K_INTERSECTION,
    K_LANE,
    K_ROUTE,
    Boxes,
    Maps,
    contained,
    group_pairs,
    intersects_pairs,
    overlap,
    polygons_from_rings,
    unique_rows,
)
from drift.scoring.fast.plan import AGENT, REF, Plan
from drift.scoring.fast.sim import interpolate_batch
from drift.scoring.metric_cache import AGENT_CLASSES, Observation
from drift.scoring.reference import metrics as M
from drift.scoring.reference.comfort import (
    HISTORY_INTERVAL_US,
    comfort,
    history_comfort,
    history_states,
)

ANGLE_MARGIN = 1e-9  # rad: closer to 30° / 150° than this, the exact nuPlan angle is recomputed


class Fallback(Exception):
    """A batch the fast kernels do not cover exactly (duplicate track ids in a step)."""


def nc_candidates(
    obs: Boxes, corners: np.ndarray, ego_box: np.ndarray, pscene: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(proposal, step, box) of every ego-polygon / observation-box intersection (navsim.md §3.7):
    every proposal, steps 0 … 40; boxes narrowed by track and step boxes before GEOS decides."""
    P, T = ego_box.shape[:2]
    swept = np.concatenate([ego_box[..., :2].min(axis=1), ego_box[..., 2:].max(axis=1)], axis=1)
    nc_p, nc_b = obs.near(np.arange(P), pscene, swept)
    nc_t = obs.step[nc_b]
    keep = nc_t < T
    nc_p, nc_b, nc_t = nc_p[keep], nc_b[keep], nc_t[keep]
    keep = overlap(ego_box[nc_p, nc_t], obs.box[nc_b])
    nc_p, nc_b, nc_t = nc_p[keep], nc_b[keep], nc_t[keep]
    if len(nc_p):
        hit = intersects_pairs(shapely.polygons(corners[nc_p, nc_t]), obs.polygon(nc_b))
        nc_p, nc_b, nc_t = nc_p[hit], nc_b[hit], nc_t[hit]
    return nc_p, nc_t, nc_b


def ttc_candidates(
    obs: Boxes,
    states: np.ndarray,
    speed: np.ndarray,
    corners: np.ndarray,
    ego_box: np.ndarray,
    role: np.ndarray,
    pscene: np.ndarray,
    last: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(proposal, step, offset index, box) of every hit of the projected ego polygon (navsim.md
    §3.10): agents and human, t = 0 … last, k ∈ {0, 3, 6, 9}."""
    P = len(states)
    ttc_props = np.flatnonzero(role != REF)
    window = slice(0, last + 1)
    speed_t = speed[ttc_props, window]  # (n, last+1)
    heading = states[ttc_props, window, HEADING]
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=-1)  # (n, last+1, 2)
    velocity = speed_t[..., None] * direction  # speed·(cos θ, sin θ), as the reference
    # swept box: the ego box moved by 0 … 0.9 s along (the shifts are collinear and grow with k)
    far = velocity * (0.1 * M.TTC_OFFSETS[-1])
    box_t = ego_box[ttc_props, window]
    lo = box_t[..., :2] + np.minimum(far, 0.0)
    hi = box_t[..., 2:] + np.maximum(far, 0.0)
    swept = np.concatenate([lo.min(axis=1), hi.max(axis=1)], axis=1)
    row = np.full(P, -1)
    row[ttc_props] = np.arange(len(ttc_props))
    cand_p, cand_b = obs.near(ttc_props, pscene[ttc_props], swept)
    cand_step = obs.step[cand_b]
    tt_p, tt_b, tt_t, tt_k = [], [], [], []
    for ki, k in enumerate(M.TTC_OFFSETS):
        t = cand_step - k
        sel = np.flatnonzero((t >= 0) & (t <= last))
        p, b, t = cand_p[sel], cand_b[sel], t[sel]
        keep = speed_t[row[p], t] >= M.TTC_STOPPED_SPEED
        p, b, t = p[keep], b[keep], t[keep]
        shift = velocity[row[p], t] * (0.1 * k)  # (m, 2), the reference's shift
        keep = overlap(ego_box[p, t] + np.concatenate([shift, shift], axis=1), obs.box[b])
        p, b, t, shift = p[keep], b[keep], t[keep], shift[keep]
        if len(b):
            poly = shapely.polygons(corners[p, t] + shift[:, None, :])
            hit = intersects_pairs(poly, obs.polygon(b))
            p, b, t = p[hit], b[hit], t[hit]
        tt_p.append(p), tt_b.append(b), tt_t.append(t), tt_k.append(np.full(len(b), ki))
    tt_p, tt_b, tt_t, tt_k = (np.concatenate(a) for a in (tt_p, tt_b, tt_t, tt_k))
    return tt_p, tt_t, tt_k, tt_b


@dataclass
class Areas:
    """The ego areas (navsim.md §3.6) the metrics read, (P, T) unless noted."""

    non_drivable: np.ndarray
    onc_props: np.ndarray  # (n,) the proposals whose DDC is computed
    oncoming: np.ndarray
    centre_in_box: np.ndarray  # v2 only (all False in v1)
    multiple_lanes: np.ndarray  # only at the (p, t) of NC / TTC hits
    rear_in_box: np.ndarray  # only at the (p, t) of NC / TTC hits


def ego_areas(
    maps: Maps,
    states: np.ndarray,
    corners: np.ndarray,
    centres: np.ndarray,
    role: np.ndarray,
    pscene: np.ndarray,
    v2: bool,
    hit_pt: np.ndarray,
    non_drivable: np.ndarray | None = None,
) -> Areas:
    """Ego areas only where a metric reads them: drivable-area corners and route-lane centres at
    every step, MULTIPLE_LANES and the rear axle in an intersection only at the flat (p·T + t)
    indices ``hit_pt`` of NC / TTC hits. non_drivable: :func:`non_drivable_steps` of these
    proposals when already known."""
    P, T = states.shape[:2]
    if non_drivable is None:
        non_drivable = non_drivable_steps(maps, pscene, corners)
    onc_props = np.flatnonzero((role == AGENT) if not v2 else np.ones(P, dtype=bool))
    g, st, _, _ = contained(maps, pscene[onc_props], centres[onc_props][:, :, None], K_ROUTE)
    on_route = np.zeros((len(onc_props), T), dtype=bool)
    on_route[g, st] = True
    oncoming = np.zeros((P, T), dtype=bool)
    oncoming[onc_props] = ~on_route
    centre_in_box = np.zeros((P, T), dtype=bool)
    if v2:
        g, st, _, _ = contained(maps, pscene, centres[:, :, None], K_INTERSECTION)
        centre_in_box[g, st] = True
    hp, ht = hit_pt // T, hit_pt % T
    ml_pt = np.zeros((P, T), dtype=bool)
    rear_pt = np.zeros((P, T), dtype=bool)
    if len(hp):
        g, _, _, lane = contained(maps, pscene[hp], corners[hp, ht][:, None], K_LANE)
        key, n_in = np.unique(g * max(len(maps.sizes), 1) + lane, return_counts=True)
        owner = key // max(len(maps.sizes), 1)
        touched = np.bincount(owner, minlength=len(hp))
        full = np.zeros(len(hp), dtype=bool)
        full[owner[n_in == 4]] = True
        ml_pt[hp, ht] = (touched > 1) & ~full
        g, _, _, _ = contained(maps, pscene[hp], states[hp, ht][:, None, None, :2], K_INTERSECTION)
        rear_pt[hp[g], ht[g]] = True
    return Areas(non_drivable, onc_props, oncoming, centre_in_box, ml_pt, rear_pt)


def non_drivable_steps(maps: Maps, pscene: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """(P, T) whether a corner of the ego polygon (P, T, 4, 2) is outside every drivable polygon
    of its scene's map (navsim.md §3.6, §3.8); pscene (P,): the map row of each proposal."""
    P, T = corners.shape[:2]
    g, st, k, _ = contained(maps, pscene, corners, K_DRIVABLE)
    corner_ok = np.zeros((P, T, 4), dtype=bool)
    corner_ok[g, st, k] = True
    return corner_ok.sum(axis=-1) < 4


# ---- nuPlan relative angle ----------------------------------------------------------------------
def relative_angles(poses: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``metrics.relative_angle`` for (n, 3) poses and (n, 2) points, the dot product clipped to
    [−1, 1] as there (navsim.md §3.7: a point on the heading line is 0° / 180°, not nuPlan's NaN
    when rounding pushes the dot product past ±1); values within ANGLE_MARGIN of 30° / 150°, and
    points on the rear axle (NaN), are recomputed with the reference function (whose BLAS dot
    products may round differently)."""
    if len(poses) == 0:
        return np.zeros(0)
    hx, hy = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    vx, vy = points[:, 0] - poses[:, 0], points[:, 1] - poses[:, 1]
    norm = np.sqrt(vx * vx + vy * vy)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = hx * (vx / norm) + hy * (vy / norm)
    angle = np.where(norm == 0, 0.0, np.arccos(np.clip(cos, -1.0, 1.0)))
    near = (
        (np.abs(angle - M.AHEAD_ANGLE) <= ANGLE_MARGIN)
        | (np.abs(angle - M.BEHIND_ANGLE) <= ANGLE_MARGIN)
        | (norm < 1e-100)
        | ~np.isfinite(angle)
    )
    for i in np.flatnonzero(near):
        angle[i] = M.relative_angle(poses[i], points[i])
    return angle


# ---- metric kernels ---------------------------------------------------------------------------------
def ddc_batch(d: np.ndarray) -> np.ndarray:
    """metrics.driving_direction_compliance from the masked step lengths d (P, T) -> (P,).

    The window sums d[p, max(0, t−10) : t+1].sum() replicate numpy's pairwise summation: fewer
    than 8 terms left to right from 0.0, 8…15 terms as eight partial sums combined in a tree and
    the rest added in order."""
    P, T = d.shape
    horizon = M.DDC_HORIZON + 1
    worst = np.full(P, -np.inf)

    def pairwise(cols: list[np.ndarray]) -> np.ndarray:
        if len(cols) < 8:
            total = np.zeros_like(cols[0])
            for c in cols:
                total = total + c
            return total
        r = cols[:8]
        total = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
        for c in cols[8:]:
            total = total + c
        return total

    for t in range(min(T, horizon - 1)):  # the short windows at the start
        worst = np.maximum(worst, pairwise([d[:, i] for i in range(t + 1)]))
    if T >= horizon:
        windows = np.lib.stride_tricks.sliding_window_view(d, horizon, axis=1)  # (P, T−10, 11)
        sums = pairwise([windows[..., i] for i in range(horizon)])
        worst = np.maximum(worst, sums.max(axis=1))
    return np.where(worst < M.DDC_COMPLIANCE, 1.0, np.where(worst < M.DDC_VIOLATION, 0.5, 0.0))


def lane_keeping_batch(
    lines: np.ndarray, scene: np.ndarray, centres: np.ndarray, skip: np.ndarray
) -> np.ndarray:
    """LK (n,) of n proposals: scene (n,), centres (n, T, 2), skip (n, T) in an intersection.

    A run of 20 consecutive counted steps covers a multiple-of-20 position of the sequence of
    non-skipped steps; if the centre is within 0.5 m at each of those positions, LK = 1 without
    measuring the other steps."""
    n, T = skip.shape
    lk = np.ones(n)
    if n == 0:
        return lk
    position = np.cumsum(~skip, axis=1) - 1
    probe = ~skip & (position % M.LK_HORIZON == 0)
    pp, pt = np.nonzero(probe)
    dist = shapely.distance(lines[scene[pp]], shapely.points(centres[pp, pt]))
    full = np.unique(pp[dist > M.LK_DEVIATION])
    if len(full):
        dist = shapely.distance(
            np.repeat(lines[scene[full]], T), shapely.points(centres[full].reshape(-1, 2))
        ).reshape(-1, T)
        lk[full] = lane_keeping_counter(dist > M.LK_DEVIATION, skip[full])
    return lk


def lane_keeping_counter(off: np.ndarray, skip: np.ndarray) -> np.ndarray:
    """metrics.lane_keeping's counter: off (P, T) distance > 0.5, skip (P, T) in intersection."""
    counted = off & ~skip
    reset = ~off & ~skip
    c = np.cumsum(counted, axis=1)
    base = np.maximum.accumulate(np.where(reset, c, 0), axis=1)
    return np.where(((c - base) >= M.LK_HORIZON).any(axis=1), 0.0, 1.0)


def resolve_nc(
    observations: list[Observation],
    obs: Boxes,
    states: np.ndarray,
    corners: np.ndarray,
    speed: np.ndarray,
    non_drivable: np.ndarray,
    multiple: np.ndarray,
    hp: np.ndarray,
    ht: np.ndarray,
    hb: np.ndarray,
    P: int,
) -> tuple[np.ndarray, np.ndarray]:
    """NC (P,) and first at-fault step (P,) from the hits (proposal hp, step ht, box hb) of the
    ego polygon: every hit classified in numpy (navsim.md §3.7), then the per-proposal ignore
    lists replayed in step order over the hits only."""
    nc = np.ones(P)
    first = np.full(P, -1)
    if len(hp) == 0:
        return nc, first
    track = obs.track[hb]
    scene = obs.scene[hb]
    if not unique_rows(hp, ht, track):  # a track twice in one step: order would matter
        raise Fallback
    is_agent = np.array(
        [observations[u].is_agent[i] for u, i in zip(scene, track, strict=True)], dtype=bool
    )
    first_speed = np.array(
        [observations[u].first_speed[i] for u, i in zip(scene, track, strict=True)]
    )
    agent_type = np.array(
        [observations[u].types[i] in AGENT_CLASSES for u, i in zip(scene, track, strict=True)],
        dtype=bool,
    )
    stopped_ego = speed[hp, ht] <= M.STOPPED_SPEED
    stopped_track = ~stopped_ego & (~is_agent | (first_speed <= M.STOPPED_SPEED))
    active = ~stopped_ego & ~stopped_track
    centroid = shapely.get_coordinates(shapely.centroid(obs.polygon(hb)))
    angle = np.zeros(len(hp))
    ia = np.flatnonzero(active)
    angle[ia] = relative_angles(states[hp[ia], ht[ia]][:, [X, Y, HEADING]], centroid[ia])
    rear = active & (angle > M.BEHIND_ANGLE)
    front = np.zeros(len(hp), dtype=bool)
    ifr = np.flatnonzero(active & ~rear)
    if len(ifr):
        bumper = shapely.linestrings(corners[hp[ifr], ht[ifr]][:, [0, 3]])
        front[ifr] = shapely.intersects(bumper, obs.polygon(hb[ifr]))
    lateral = active & ~rear & ~front
    at_fault = front | stopped_track | (lateral & (multiple[hp, ht] | non_drivable[hp, ht]))
    value = np.where(agent_type, 0.0, 0.5)
    order = np.lexsort((ht, hp))
    ignored: set[tuple[int, int]] = set()
    for i in order:
        p = int(hp[i])
        key = (p, int(track[i]))
        if key in ignored:
            continue
        if at_fault[i]:
            nc[p] = min(nc[p], value[i])
            if first[p] < 0:
                first[p] = ht[i]
        else:
            ignored.add(key)
    return nc, first


def resolve_ttc(
    obs: Boxes,
    states: np.ndarray,
    non_drivable: np.ndarray,
    multiple: np.ndarray,
    rear_in: np.ndarray,
    hp: np.ndarray,
    ht: np.ndarray,
    hk: np.ndarray,
    hb: np.ndarray,
    P: int,
) -> tuple[np.ndarray, np.ndarray]:
    """TTC (P,) and its step (P,) from the hits (proposal hp, step ht, offset index hk, box hb at
    step ht + offset) of the projected ego polygon (navsim.md §3.10): violations decided in
    numpy, the temporary ignore lists replayed in (t, k) order over the hits only."""
    ttc = np.ones(P)
    first = np.full(P, -1)
    if len(hp) == 0:
        return ttc, first
    if not unique_rows(hp, ht, hk, obs.track[hb]):
        raise Fallback
    centroid = shapely.get_coordinates(shapely.centroid(obs.polygon(hb)))
    angle = relative_angles(states[hp, ht][:, [X, Y, HEADING]], centroid)
    risky = multiple[hp, ht] | non_drivable[hp, ht] | rear_in[hp, ht]
    violated = (angle < M.AHEAD_ANGLE) | (risky & (angle <= M.BEHIND_ANGLE))
    track = obs.track[hb]
    order = np.lexsort((hk, ht, hp))
    ignored: set[tuple[int, int]] = set()
    done: set[int] = set()
    for i in order:
        p = int(hp[i])
        if p in done:
            continue
        key = (p, int(track[i]))
        if key in ignored:
            continue
        if violated[i]:
            ttc[p], first[p] = 0.0, ht[i]
            done.add(p)
        else:
            ignored.add(key)
    return ttc, first


def traffic_lights(
    observations: list[Observation],
    ego_box: np.ndarray,
    corners: np.ndarray,
    scene_start: np.ndarray,
    scene_count: np.ndarray,
    T: int,
) -> np.ndarray:
    """TLC (P,): 0 if the ego polygon meets a red-light polygon at any step (navsim.md §4.1)."""
    tlc = np.ones(len(ego_box))
    rings, scene, step = [], [], []
    for u, obs in enumerate(observations):
        for t, (_, polys) in enumerate(obs.red_lights[:T]):
            rings.extend(polys)
            scene.extend([u] * len(polys))
            step.extend([t] * len(polys))
    if not rings:
        return tlc
    sizes = np.fromiter((len(r) for r in rings), dtype=np.int64, count=len(rings))
    coords = np.concatenate(rings).astype(np.float64, copy=False).reshape(-1, 2)
    first = np.cumsum(sizes) - sizes
    red_box = np.concatenate(
        [np.minimum.reduceat(coords, first, axis=0), np.maximum.reduceat(coords, first, axis=0)],
        axis=1,
    )
    items, p = group_pairs(np.array(scene), scene_start, scene_count)
    t = np.array(step)[items]
    ok = overlap(ego_box[p, t], red_box[items])
    p, t, items = p[ok], t[ok], items[ok]
    if len(p):
        need, inverse = np.unique(items, return_inverse=True)
        red = polygons_from_rings([rings[i] for i in need])
        hit = shapely.intersects(shapely.polygons(corners[p, t]), red[inverse])
        tlc[np.unique(p[hit])] = 0.0
    return tlc


# ---- comfort ---------------------------------------------------------------------------------------
def comfort_v1_batch(plan: Plan, states: np.ndarray, agents: np.ndarray) -> np.ndarray:
    values, uncertain = comfort_batch(states[agents], "v1")
    for r in np.flatnonzero(uncertain):  # the reference's own batch: [PDM-Closed, agent]
        ref = plan.ref_prop[plan.prop_scene[agents[r]]]
        values[r] = comfort(states[[ref, agents[r]]], "v1")[1]
    return values


def _histories(plan: Plan) -> list[np.ndarray | None]:
    """``comfort.history_states`` of every scene (None without a past), batched where the pasts
    have the same shape (row-wise the same interpolation)."""
    out: list[np.ndarray | None] = [None] * len(plan.scenes)
    groups: dict[tuple, list[int]] = {}
    for u, cache in enumerate(plan.scenes):
        if cache.past_states is None:
            continue
        times = np.asarray(cache.past_times_us, dtype=np.int64)
        count = len(range(int(times[0]), int(times[-1]), HISTORY_INTERVAL_US))
        groups.setdefault((np.shape(cache.past_states), len(times), count), []).append(u)
    for (_, _, count), members in groups.items():
        if count < 2:
            for u in members:
                cache = plan.scenes[u]
                out[u] = history_states(cache.past_times_us, cache.past_states)
            continue
        times = np.stack([np.asarray(plan.scenes[u].past_times_us, np.int64) for u in members])
        past = np.stack([np.asarray(plan.scenes[u].past_states, np.float64) for u in members])
        samples = times[:, :1] + HISTORY_INTERVAL_US * np.arange(count, dtype=np.int64)
        states = interpolate_batch(times, past, samples)[:, :-1]
        states[..., [STEERING_RATE, ANGULAR_VELOCITY, ANGULAR_ACCELERATION]] = 0.0
        for j, u in enumerate(members):
            out[u] = states[j]
    return out


def history_comfort_batch(plan: Plan, states: np.ndarray, agents: np.ndarray) -> np.ndarray:
    histories = _histories(plan)
    scene = plan.prop_scene[agents]
    hc = np.ones(len(agents))
    with_history = np.array([histories[u] is not None for u in scene], dtype=bool)
    idx = np.flatnonzero(with_history)
    if len(idx) == 0:
        return hc
    shapes = {histories[scene[i]].shape for i in idx}
    if len(shapes) == 1:
        past = np.stack([histories[scene[i]] for i in idx])
        values, uncertain = comfort_batch(np.concatenate([past, states[agents[idx]]], axis=1), "v2")
    else:
        values = np.zeros(len(idx))
        uncertain = np.ones(len(idx), dtype=bool)  # computed below, as the reference does
    for j in np.flatnonzero(uncertain):
        i = idx[j]
        ref = plan.ref_prop[scene[i]]
        values[j] = history_comfort(histories[scene[i]], states[[ref, agents[i]]])[1]
    hc[idx] = values
    return hc
