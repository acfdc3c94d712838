"""The `synth` source: plan shards over networks and build each one from a SUMO simulation."""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from drift.data.map import MapLayers
from drift.data.scene import NUM_PAST_STATES, Scene, scene_token
from drift.data.stages import stage
from drift.data.synth.camera import CameraModel
from drift.data.synth.regions import SPLITS
from drift.data.synth.scene_frames import render_frames
from drift.data.synth.scenes import SceneCutter
from drift.data.synth.sim_inputs import network_index, region_edges, simulation_inputs
from drift.errors import DriftError

STATIONARY_SPEED = 0.5  # m/s: an ego below this at the current frame counts as standing
MAX_SIMULATIONS = 8  # per network: a small region may need several seeded simulations
TURNAROUND_RAD = np.deg2rad(
    150.0
)  # a heading change beyond this within a window is a U-turn  # a shard whose region yields too few scenes simulates again, new seed


@dataclass(frozen=True)
class ShardJob:
    index: int
    split: str
    seed: int
    network: str
    demand_seed: int
    first_index: int  # global scene index of the shard's first scene (tokens)
    count: int
    image_width: int
    synth: dict  # SynthConfig fields
    fallbacks: tuple[str, ...] = ()  # networks that fill up a shard its own region cannot


def _seed_of(*parts: object) -> int:
    return int(hashlib.sha256("|".join(map(str, parts)).encode()).hexdigest()[:12], 16)


def plan(split: str, count: int, seed: int, image_width: int, synth: dict) -> list[ShardJob]:
    """Shards of at most ``synth['shard_size']`` scenes, each on one network: every network of
    ``synth['networks']`` gets its share of the ``count`` scenes by in-split road km, and every
    prefix of the shards holds each network's share within one shard (``allocate``)."""
    if split not in SPLITS:
        raise DriftError(
            f"unknown split {split!r} for source synth; valid splits: {', '.join(SPLITS)}"
        )
    networks = list(synth["networks"])
    km = [
        sum(network_index(n).edge_length[e] for e in region_edges(n, split, synth))
        for n in networks
    ]
    if sum(km) == 0:
        raise DriftError(
            f"no road of split {split!r} in networks {networks}; add networks or change region_cell_m"
        )
    # the seed only breaks ties (equal remainders, equal deadlines): a fixed rank per network
    rank = [
        int(r) for r in np.random.default_rng(_seed_of("plan", split, seed)).permutation(len(km))
    ]
    by_km = [networks[i] for i in np.argsort(-np.asarray(km), kind="stable") if km[i] > 0]
    jobs, first = [], 0
    for index, (which, size) in enumerate(allocate(km, count, int(synth["shard_size"]), rank)):
        network = networks[which]
        jobs.append(
            ShardJob(
                index=index,
                split=split,
                seed=seed,
                network=network,
                demand_seed=demand_seed(split, seed, index),
                first_index=first,
                count=size,
                image_width=image_width,
                synth=dict(synth),
                fallbacks=tuple(n for n in by_km if n != network),
            )
        )
        first += size
    return jobs


def job_cost(job: ShardJob) -> float:
    """A shard's relative cost for the build's scheduling: its simulation dominates, and that
    grows with the traffic, drawn per road km of the split's region and hour (demand.py), times
    the simulated seconds."""
    synth = job.synth
    km = sum(
        network_index(job.network).edge_length[e]
        for e in region_edges(job.network, job.split, synth)
    )
    return km * (synth["warmup_s"] + synth["sim_duration_s"])


def allocate(
    km: list[float], count: int, shard_size: int, rank: list[int]
) -> list[tuple[int, int]]:
    """(network index, scenes) of each shard, in build order.

    Each network gets its share ``count · km / Σkm`` of the scenes, rounded by largest remainder
    (within one scene), cut into near-equal shards of at most ``shard_size`` scenes: so a small
    build still spreads over the networks (60 test scenes: DRT 32, A10KW 15, bs3d 12, fkk_in 1),
    at the cost of at most one smaller shard (one more simulation) per network. The shards are
    ordered by earliest eligible deadline first (EEVDF, Stoica & Abdel-Wahab 1995, TR-95-22):
    among the networks that have not had more than their share of the scenes so far, the one whose
    next shard's end falls due first. Its lag bound keeps every prefix of S scenes within one
    shard of ``S · quota / count`` scenes per network, so within one shard and one scene of
    ``S · km / Σkm``; ``rank`` (lower first) breaks ties."""
    shares = [Fraction(k) / Fraction(sum(km)) for k in km]  # exact: the same plan on any machine
    quota = [int(count * share) for share in shares]
    left_over = sorted(range(len(km)), key=lambda j: (-(count * shares[j] - quota[j]), rank[j]))
    for j in left_over[: count - sum(quota)]:
        quota[j] += 1
    shards = [_near_equal(n, shard_size) for n in quota]
    weight = [Fraction(n, count) for n in quota]  # all networks end together: EEVDF's steady case
    taken, held, done, order = [0] * len(km), [0] * len(km), 0, []
    while done < count:
        eligible = [
            j for j in range(len(km)) if taken[j] < len(shards[j]) and weight[j] * done >= held[j]
        ]  # never empty: the lags weight · done − held sum to 0, a finished network's is < 0
        j = min(eligible, key=lambda j: ((held[j] + shards[j][taken[j]]) / weight[j], rank[j]))
        size = shards[j][taken[j]]
        order.append((j, size))
        taken[j], held[j], done = taken[j] + 1, held[j] + size, done + size
    return order


def _near_equal(scenes: int, shard_size: int) -> list[int]:
    """``scenes`` in the fewest shards of at most ``shard_size``, their sizes one apart at most."""
    shards = -(-scenes // shard_size)
    return [scenes // shards + (k < scenes % shards) for k in range(shards)]


def _plausible(states: np.ndarray, synth: dict) -> bool:
    """A window a real car could drive: SUMO takes tight junction turns (and U-turns across a
    median) at speeds no tyre holds; such windows are simulation artifacts, not driving."""
    lateral = np.abs(states[:, 6])  # ay = v · yaw rate
    if lateral.max() > synth["max_lateral_accel"]:
        return False
    if synth["allow_turnarounds"]:
        return True
    turn = np.abs(np.unwrap(states[:, 2]) - states[0, 2])
    return bool(turn.max() < TURNAROUND_RAD)


def _constant_velocity_like(states: np.ndarray, threshold_m: float) -> bool:
    """True when the logged future stays within ``threshold_m`` of the constant-velocity
    trajectory (navsim.md §5.1) for 4 s: a near-trivial scene (prefilter of the curation)."""
    if threshold_m <= 0:
        return False
    current = states[NUM_PAST_STATES]
    future = states[NUM_PAST_STATES + 5 : NUM_PAST_STATES + 41 : 5, :2]  # 0.5 … 4.0 s
    c, s = np.cos(current[2]), np.sin(current[2])
    local = (future - current[:2]) @ np.array([[c, -s], [s, c]])
    speed = float(np.hypot(current[3], current[4]))
    cv = np.column_stack([(np.arange(8) + 1) * 0.5 * speed, np.zeros(8)])
    return bool(np.linalg.norm(local - cv, axis=1).max() < threshold_m)


def _select(
    cutter: SceneCutter,
    candidates: list,
    rng: np.random.Generator,
    n_runs: int,
    synth: dict,
    taken: dict,
):
    """Greedy, seeded, balanced choice of runs: at most ``straight_max_fraction`` straight and
    ``stationary_max_fraction`` standing still; deferred runs fill up when turns run out."""
    order = rng.permutation(len(candidates))
    chosen, deferred, straight, stationary = [], [], 0, 0
    gap = int(round(synth["min_run_gap_s"] * 10))
    for i in order:
        if len(chosen) >= n_runs:
            break
        cand = candidates[i]
        starts = taken.setdefault(cand.agent, [])
        if len(starts) >= synth["max_runs_per_vehicle"] or any(
            abs(cand.step - s) < gap for s in starts
        ):
            continue
        window = cutter.ego_states(cand.agent, cand.rows)
        if not _plausible(window, synth) or _constant_velocity_like(
            window, synth["trivial_deviation_m"]
        ):
            continue
        rows = cand.rows[: NUM_PAST_STATES + 51]
        pose = cutter.ego_states(cand.agent, rows[NUM_PAST_STATES - 1 : NUM_PAST_STATES + 2])[1, :3]
        blocks, lanes = cutter.route(cand.agent, rows)
        command, _ = cutter.command_at(rows[NUM_PAST_STATES], pose, blocks, lanes)
        standing = cutter.log.row_state[rows[NUM_PAST_STATES], 3] < STATIONARY_SPEED
        if (command == 1 and straight >= synth["straight_max_fraction"] * n_runs) or (
            standing and stationary >= synth["stationary_max_fraction"] * n_runs
        ):
            deferred.append(cand)
            continue
        straight += command == 1
        stationary += standing
        starts.append(cand.step)
        chosen.append(cand)
    for cand in deferred:  # not enough turning scenes: fill with straight ones
        if len(chosen) >= n_runs:
            break
        starts = taken[cand.agent]
        if len(starts) < synth["max_runs_per_vehicle"] and all(
            abs(cand.step - s) >= gap for s in starts
        ):
            starts.append(cand.step)
            chosen.append(cand)
    return chosen


def demand_seed(split: str, seed: int, index: int) -> int:
    """The seed of shard ``index``'s demand and selection (ShardJob.demand_seed)."""
    return _seed_of("demand", split, seed, index)


def simulation_seed(demand_seed: int, network: str, attempt: int, balanced: bool) -> int:
    """The seed of a shard's ``attempt``-th simulation on ``network``: pass 1 (balanced) and
    pass 2 draw different seeds for the same attempt number (build_shard)."""
    return _seed_of(demand_seed, network, attempt if balanced else MAX_SIMULATIONS + attempt)


def log_name(network: str, split: str, seed: int, index: int, attempt: int) -> str:
    """A simulation's log name in its scenes (drift/closed_loop/provenance.py parses it)."""
    return f"synth-{network}-{split}-s{seed}-{index:05d}-{attempt}"


def build_shard(
    job: ShardJob, keep: Callable[[Scene, MapLayers], bool] | None = None
) -> tuple[list[Scene], np.ndarray, dict]:
    """Simulate, select and cut ``job.count`` scenes; returns them, their camera frames and the
    shard's statistics. ``keep`` (build-time annotation and curation) may add metric-cache fields
    to a scene and drop it; dropped scenes are replaced from more candidates or simulations.
    A region too small to fill the shard hands over to the job's fallback networks, in order."""
    synth = job.synth
    run_length = int(synth["scenes_per_run"])
    rng = np.random.default_rng(job.demand_seed)
    camera = CameraModel.cam_f0(job.image_width)
    scenes: list[Scene] = []
    images: list[np.ndarray] = []
    stats = {"candidates": 0, "kept": 0, "simulations": 0}
    straight_kept, straight_cap = 0, synth["straight_max_fraction"] * job.count
    # pass 1 keeps the command balance among kept scenes; only if that cannot fill the shard,
    # pass 2 (new seeds) fills it with whatever the simulations offer
    for balanced in (True, False):
        for network in (job.network, *job.fallbacks):
            with stage("setup"):
                inputs = simulation_inputs(network, job.split, synth)
            if not inputs.edges:
                continue
            ix, regions = inputs.index, inputs.regions
            for attempt in range(MAX_SIMULATIONS):
                sim_seed = simulation_seed(job.demand_seed, network, attempt, balanced)
                with stage("simulate"):
                    log = inputs.simulate(network, sim_seed)
                stats["simulations"] += 1
                name = log_name(network, job.split, job.seed, job.index, attempt)
                wanted = -(-(job.count - len(scenes)) // run_length)
                # with curation some scenes are dropped: take spare runs, used only while scenes are missing
                spare = 2 if keep is not None else 1
                with stage("select"):
                    cutter = SceneCutter(
                        log,
                        ix,
                        regions.lanes,
                        job.split,
                        synth["warmup_s"],
                        synth["allow_turnarounds"],
                    )
                    runs = _select(
                        cutter, cutter.candidates(run_length), rng, spare * wanted, synth, {}
                    )
                for cand in runs:
                    predecessor = ""
                    frames: dict = {}  # the run's rendered frames, shared where inputs agree
                    for offset in range(run_length):
                        if len(scenes) >= job.count:
                            break
                        index = job.first_index + len(scenes)
                        token = scene_token("synth", job.split, job.seed, index)
                        with stage("cut"):
                            scene, extra = cutter.cut(
                                cand, offset, token, predecessor, name, synth["agent_radius_m"]
                            )
                        stats["candidates"] += 1
                        if (
                            keep is not None
                            and scene.command == "straight"
                            and balanced
                            and straight_kept >= straight_cap
                        ):
                            # command balance among the kept scenes: curation drops more turns
                            predecessor = ""
                            continue
                        if keep is not None:
                            with stage("curate"):
                                kept = keep(scene, ix.layers)
                            if not kept:
                                predecessor = ""  # the next scene of the run loses its predecessor
                                continue
                        with stage("render"):
                            images.append(
                                render_frames(cutter, scene, extra["patch"], camera, frames)
                            )
                        scenes.append(scene)
                        straight_kept += scene.command == "straight"
                        predecessor = token
                    if len(scenes) >= job.count:
                        break
                if len(scenes) >= job.count:
                    stats["kept"] = len(scenes)
                    return scenes, np.stack(images), stats
    raise DriftError(
        f"shard {job.index} (split {job.split}, networks {[job.network, *job.fallbacks]}): only "
        f"{len(scenes)} of {job.count} scenes after {stats['simulations']} simulations; "
        "raise data.synth.trips_per_km_hour or sim_duration_s"
    )
