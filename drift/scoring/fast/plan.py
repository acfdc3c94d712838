"""Which proposals one call of the fast scorer simulates, and the simulation of all of them.

Per distinct metric cache (scene) the proposals are [PDM-Closed, the agents of that scene in
request order, the human (v2 with the human filter)]; identical simulator inputs across plans
and versions are simulated once (:func:`simulate_plans`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drift.scoring.constants import HEADING, NUM_PROPOSAL_STATES, X, Y
from drift.scoring.fast.sim import (
    agent_inputs,
    interpolate_batch,
    local_to_global_batch,
    sample_times_us,
    simulate_batch,
)
from drift.scoring.metric_cache import MetricCache
from drift.scoring.reference.pdm_score import TRAJECTORY_INTERVAL_S
from drift.scoring.reference.simulation import reference_proposal_states

REF, AGENT, HUMAN = 0, 1, 2  # proposal roles


@dataclass
class Plan:
    """The proposals of one version's batch, grouped by distinct cache (scene).

    Per scene u the proposals are [PDM-Closed, agents of u in request order, human?]."""

    version: str
    scenes: list[MetricCache]
    prop_scene: np.ndarray  # (P,)
    prop_role: np.ndarray  # (P,)
    request_prop: np.ndarray  # (R,) the agent proposal of each request
    ref_prop: np.ndarray  # (U,) PDM-Closed proposal of each scene
    human_prop: np.ndarray  # (U,) human proposal or −1
    inputs: np.ndarray  # (P, 41, 11) simulator references
    initial: np.ndarray  # (P, 11) initial ego state of each proposal


def plan_requests(
    caches: Sequence[MetricCache], poses_local: np.ndarray, version: str, human_filter: bool
) -> Plan:
    """Distinct caches, proposal layout and simulator inputs (navsim.md §3.1–3.2, §4.2);
    poses_local (R, N, 3)."""
    index: dict[int, int] = {}
    scenes: list[MetricCache] = []
    request_scene = np.empty(len(caches), dtype=np.int64)
    for r, cache in enumerate(caches):
        u = index.setdefault(id(cache), len(scenes))
        if u == len(scenes):
            scenes.append(cache)
        request_scene[r] = u
    U = len(scenes)
    with_human = np.array(
        [version == "v2" and human_filter and c.human_trajectory is not None for c in scenes],
        dtype=bool,
    )
    agents_per_scene = np.bincount(request_scene, minlength=U)
    per_scene = 1 + agents_per_scene + with_human
    start = np.cumsum(per_scene) - per_scene
    P = int(per_scene.sum())
    prop_scene = np.repeat(np.arange(U), per_scene)
    prop_role = np.full(P, AGENT, dtype=np.int64)
    prop_role[start] = REF
    human_prop = np.where(with_human, start + per_scene - 1, -1)
    prop_role[human_prop[with_human]] = HUMAN
    # agents in request order within each scene
    order = np.argsort(request_scene, kind="stable")
    rank = np.empty(len(caches), dtype=np.int64)
    counts_before = np.cumsum(agents_per_scene) - agents_per_scene
    rank[order] = np.arange(len(caches)) - np.repeat(counts_before, agents_per_scene)
    request_prop = start[request_scene] + 1 + rank

    ego = np.stack([c.ego_state for c in scenes]).astype(np.float64)
    t0 = np.array([c.time_us for c in scenes], dtype=np.int64)
    inputs = np.empty((P, NUM_PROPOSAL_STATES, ego.shape[1]), dtype=np.float64)
    inputs[start] = _reference_inputs(scenes, t0)
    poses = np.asarray(poses_local, dtype=np.float64)
    if len(caches):
        origins = ego[request_scene][:, [X, Y, HEADING]]
        inputs[request_prop] = agent_inputs(
            ego[request_scene],
            t0[request_scene],
            local_to_global_batch(poses, origins),
            TRAJECTORY_INTERVAL_S,
        )
    if with_human.any():
        hs = np.flatnonzero(with_human)
        human = np.stack([np.asarray(scenes[u].human_trajectory, dtype=np.float64) for u in hs])
        inputs[human_prop[hs]] = agent_inputs(
            ego[hs],
            t0[hs],
            local_to_global_batch(human, ego[hs][:, [X, Y, HEADING]]),
            TRAJECTORY_INTERVAL_S,
        )
    return Plan(
        version,
        scenes,
        prop_scene,
        prop_role,
        request_prop,
        start,
        human_prop,
        inputs,
        ego[prop_scene],
    )


def _reference_inputs(scenes: list[MetricCache], t0: np.ndarray) -> np.ndarray:
    """The cached PDM-Closed trajectories sampled at the 41 proposal times -> (U, 41, 11)."""
    shapes = {np.shape(c.pdm_states) for c in scenes}
    if len(shapes) == 1:
        return interpolate_batch(
            np.stack([c.pdm_times_us for c in scenes]),
            np.stack([c.pdm_states for c in scenes]).astype(np.float64),
            sample_times_us(t0),
        )
    return np.stack(
        [reference_proposal_states(c.pdm_times_us, c.pdm_states, c.time_us) for c in scenes]
    )


def subplan(plan: Plan, props: np.ndarray, keep_scenes: bool = False) -> tuple[Plan, np.ndarray]:
    """The plan restricted to proposals ``props`` (sorted plan indices) and the scenes they belong
    to (every scene of the plan, in order, with ``keep_scenes``) -> (that plan, the (U',) plan
    scene index of each of its scenes). Requests whose agent is left out are dropped; a left-out
    PDM-Closed or human reads −1."""
    props = np.asarray(props, dtype=np.int64)
    remap = np.full(len(plan.prop_scene), -1, dtype=np.int64)
    remap[props] = np.arange(len(props))
    used = np.arange(len(plan.scenes)) if keep_scenes else np.unique(plan.prop_scene[props])
    scene_remap = np.full(len(plan.scenes), -1, dtype=np.int64)
    scene_remap[used] = np.arange(len(used))
    requests = remap[plan.request_prop]
    humans = plan.human_prop[used]
    part = Plan(
        plan.version,
        [plan.scenes[u] for u in used],
        scene_remap[plan.prop_scene[props]],
        plan.prop_role[props],
        requests[requests >= 0],
        remap[plan.ref_prop[used]],
        np.where(humans >= 0, remap[np.maximum(humans, 0)], -1),
        plan.inputs[props],
        plan.initial[props],
    )
    return part, used


def simulate_plans(
    plans: Sequence[Plan], solver: str, memo: dict[bytes, np.ndarray] | None = None
) -> list[np.ndarray]:
    """Simulate every proposal of every plan, identical inputs once -> per plan (P, 41, 11).

    memo: simulator input key -> simulated states, read and extended (one call's proposals
    simulated in an earlier phase of the same call are not simulated again)."""
    keys: dict[bytes, int] = {}
    unique: list[int] = []
    where: list[np.ndarray] = []
    all_inputs = np.concatenate([p.inputs for p in plans])
    all_initial = np.concatenate([p.initial for p in plans])
    slot = np.empty(len(all_inputs), dtype=np.int64)
    names: list[bytes] = []
    known: list[tuple[int, np.ndarray]] = []
    for i in range(len(all_inputs)):
        key = all_inputs[i, :, :3].tobytes() + all_initial[i].tobytes()
        j = keys.setdefault(key, len(unique))
        if j == len(unique):
            unique.append(i)
            names.append(key)
            if memo is not None and key in memo:
                known.append((j, memo[key]))
        slot[i] = j
    todo = np.ones(len(unique), dtype=bool)
    todo[[j for j, _ in known]] = False
    shape = (len(unique), *all_inputs.shape[1:])
    distinct = np.empty(shape, dtype=np.float64)
    if todo.any():
        rows = np.asarray(unique)[todo]
        distinct[todo] = simulate_batch(all_inputs[rows], all_initial[rows], solver)
    for j, states in known:
        distinct[j] = states
    if memo is not None:
        for j in np.flatnonzero(todo):
            memo[names[j]] = distinct[j]
    simulated = distinct[slot]
    offset = 0
    for p in plans:
        where.append(simulated[offset : offset + len(p.inputs)])
        offset += len(p.inputs)
    return where
