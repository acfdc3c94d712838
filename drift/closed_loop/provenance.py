"""Where a cached synth scene came from: its simulation's inputs, seed and the ego's SUMO id.

The cache does not store the simulation, but everything needed to run it again: build.json's
``source_config`` (also the manifest's) is the complete synth config, and a scene's
``log_name`` names the network, split, build seed, shard index and attempt. Re-simulating with
those inputs gives the very log the scene was cut from, bit for bit (issue 18 design §1, 12/12
scenes measured), provided SUMO is the same version. The ego's SUMO id is not stored (agent
tokens hash only the other agents); it is found as the one ego-type vehicle whose rear-axle
states equal the scene's exactly.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass

import numpy as np

from drift.data.cache import SceneCache
from drift.data.scene import NUM_PAST_STATES, NUM_STATES, Scene
from drift.data.synth.demand import EGO_TYPE
from drift.data.synth.regions import SPLITS
from drift.data.synth.scenes import TIMESTAMP_BASE_US, SceneCutter
from drift.data.synth.sim_inputs import simulation_inputs
from drift.data.synth.simulate import STEP_LENGTH, SimLog, sumo_version
from drift.data.synth.source import demand_seed, simulation_seed
from drift.errors import DriftError

# source.log_name's format, parsed from the right: the split, seed, index and attempt are fixed
# fields, so a network name may hold any characters
LOG_NAME = re.compile(
    rf"^synth-(?P<network>.+)-(?P<split>{'|'.join(SPLITS)})"
    r"-s(?P<seed>\d+)-(?P<index>\d{5,})-(?P<attempt>\d+)$"
)
STEP_US = int(round(STEP_LENGTH * 1_000_000))  # a scene's timestamp counts 0.1 s steps


@dataclass(frozen=True)
class LogName:
    """The fields of a synth log name (source.log_name)."""

    network: str  # the network actually simulated (a shard's fallback network included)
    split: str
    seed: int  # the build's seed
    index: int  # the shard index
    attempt: int  # the simulation's number within its pass


@dataclass(frozen=True)
class SimRef:
    """One scene's simulation and ego: enough to start the same SUMO run (sumo_run.LiveSim)."""

    network: str
    split: str
    seed: int  # the build's seed
    index: int  # the shard index
    attempt: int
    balanced: bool  # build_shard's pass 1 (True) or pass 2: they share log names
    sim_seed: int  # simulate()'s seed
    step: int  # the scene's current step, SimLog numbering (state after step + 1 SUMO steps)
    ego_id: str  # the ego's SUMO vehicle id
    log_name: str


def parse_log_name(name: str) -> LogName:
    """The fields of a synth scene's ``log_name``; a DriftError for any other name (a navsim
    scene's log has no simulation behind it and cannot be driven closed loop)."""
    match = LOG_NAME.match(name)
    if match is None:
        raise DriftError(
            f"log name {name!r} is not a synth simulation's "
            "(synth-<network>-<split>-s<seed>-<index>-<attempt>): only synth scenes can be "
            "driven closed loop"
        )
    return LogName(
        network=match["network"],
        split=match["split"],
        seed=int(match["seed"]),
        index=int(match["index"]),
        attempt=int(match["attempt"]),
    )


def scene_step(scene: Scene) -> int:
    """The scene's current step in its SimLog (scenes.cut sets the timestamp from it)."""
    return (scene.timestamp_us - TIMESTAMP_BASE_US) // STEP_US


def source_config(cache: SceneCache) -> dict:
    """The synth config the cache was built with (build.json's ``source_config``, which the
    manifest repeats); a DriftError for a cache of another source."""
    source = cache.manifest.get("source")
    if source != "synth":
        raise DriftError(
            f"{cache.root}: a cache of source {source!r}; only synth caches can be driven "
            "closed loop (they keep the simulation's seeds)"
        )
    return cache.manifest["source_config"]


# the last re-simulation (see _simulated): its log, cutter and how far it was recorded
_last: dict[tuple, tuple[SimLog, SceneCutter, float | None]] = {}
# per log name, the build pass (balanced or not) whose simulation held its egos: tried first
# next time, so the scenes of a pass-2 log do not re-simulate pass 1 (and lose the held log) each
_balanced_of: dict[str, bool] = {}


def _simulated(network: str, split: str, sim_seed: int, synth: dict,
               stop_s: float | None = None) -> tuple[SimLog, SceneCutter]:  # fmt: skip
    """The log and cutter of one simulation, re-run unless it is the one resolved last: the
    scenes of a cache come in runs from one log, and a log is seconds of SUMO (design §0); only
    one is kept, as a log of the cpu profile holds hundreds of MB. Callers must not change it.
    ``stop_s``: record only the first ``stop_s`` seconds (None: the whole log; a held log
    recorded at least as far serves the call; asked further, the simulation is recorded whole)."""
    key = (network, split, sim_seed, json.dumps(synth, sort_keys=True))
    held = _last.get(key)
    recorded = None if held is None else held[2]  # how far the held log goes (None: all of it)
    covers = held is not None and (recorded is None or (stop_s is not None and recorded >= stop_s))
    if held is not None and not covers:
        # the same simulation asked for further: its scenes come in a run (a cache's order,
        # closed_loop.select first), so it is recorded whole once rather than again per scene
        stop_s = None
    if not covers:
        _last.clear()
        inputs = simulation_inputs(network, split, synth)
        log = inputs.simulate(network, sim_seed, stop_s)
        cutter = SceneCutter(
            log,
            inputs.index,
            inputs.regions.lanes,
            split,
            synth["warmup_s"],
            synth["allow_turnarounds"],
        )
        _last[key] = (log, cutter, stop_s)
    return _last[key][0], _last[key][1]


def match_ego(cutter: SceneCutter, scene: Scene, step: int) -> tuple[int, np.ndarray] | None:
    """(agent index, its rows from step − 1.5 s to + 5.0 s) of the ego-type vehicle whose
    rear-axle states equal ``scene.ego_states`` exactly, or None. Exact, not nearest: the
    states are the same computation on the same log (unique in every case measured, design §1)."""
    log = cutter.log
    for agent, rows in cutter.agent_rows.items():
        if log.agent_vtype[agent] != EGO_TYPE:
            continue
        k = np.flatnonzero(log.row_step[rows] == step)
        if not len(k) or k[0] < NUM_PAST_STATES or k[0] - NUM_PAST_STATES + NUM_STATES > len(rows):
            continue
        window = rows[k[0] - NUM_PAST_STATES : k[0] - NUM_PAST_STATES + NUM_STATES]
        if np.array_equal(cutter.ego_states(agent, window, context=True), scene.ego_states):
            return agent, window
    return None


def resolve(cache: SceneCache, token: str,
            seconds_after: float | None = None) -> tuple[SimRef, SimLog, SceneCutter]:  # fmt: skip
    """The simulation and ego of scene ``token``, its re-simulated log and the log's cutter.

    ``seconds_after``: the log is recorded only up to that long after the scene's time (None:
    the whole run). SUMO runs configured as for the whole run, so every recorded step is the
    build's; closed loop asks for its episode plus the last plan's 4 s, and saves the rest of a
    360 s cpu-profile run (tests/test_closed_loop_sim.py).

    A log name holds the attempt but not the pass (build_shard's pass 2 reuses the attempt
    numbers with other seeds): pass 1 is tried first, pass 2 when no ego matches, and the exact
    ego match is the check that the right simulation was found. Simulates with libsumo in this
    process: call it before a LiveSim starts (libsumo runs one simulation per process)."""
    synth = source_config(cache)
    built_with = cache.manifest.get("software", {}).get("sumo")  # None: a build before the key
    if built_with is not None and built_with != sumo_version():
        raise DriftError(
            f"{cache.root}: built with SUMO {built_with}, this is SUMO {sumo_version()}: "
            "its logs re-simulate only under the same version; install "
            f"eclipse-sumo=={built_with} or rebuild the cache"
        )
    scene = cache.scene(token)
    if scene.source != "synth":
        raise DriftError(
            f"scene {token} is from source {scene.source!r}: only synth scenes can be driven "
            "closed loop"
        )
    name = parse_log_name(scene.log_name)
    step = scene_step(scene)
    # recorded steps 0 … n − 1 are the states after 1 … n SUMO steps (simulate.py _record); at
    # least the scene's 5 s future (the ego match) and 2 steps more (ego_states' context rows)
    after = None if seconds_after is None else math.ceil(seconds_after / STEP_LENGTH - 1e-9)
    stop_s = None if after is None else (
        step + 1 + max(after, NUM_STATES - NUM_PAST_STATES - 1) + 2) * STEP_LENGTH  # fmt: skip
    shard_seed = demand_seed(name.split, name.seed, name.index)
    first = _balanced_of.get(scene.log_name, True)
    for balanced in (first, not first):
        sim_seed = simulation_seed(shard_seed, name.network, name.attempt, balanced)
        log, cutter = _simulated(name.network, name.split, sim_seed, synth, stop_s)
        hit = match_ego(cutter, scene, step)
        if hit is not None:
            _balanced_of[scene.log_name] = balanced
            ref = SimRef(
                network=name.network,
                split=name.split,
                seed=name.seed,
                index=name.index,
                attempt=name.attempt,
                balanced=balanced,
                sim_seed=sim_seed,
                step=step,
                ego_id=log.agent_names[hit[0]],
                log_name=scene.log_name,
            )
            return ref, log, cutter
    raise DriftError(
        f"scene {token}: no vehicle of the re-simulated log {scene.log_name} (build passes 1 "
        f"and 2) has the scene's ego states at step {step}; was the cache built with another "
        f"SUMO version (this is {sumo_version()}) or another synth config?"
    )
