"""drift-sim's library function: drive every scene of a cache closed loop, score, aggregate.

Layout of ``out``: ``episodes/<token>.json`` (one episode's metrics, end reason, planner, mode,
SUMO version) and ``episodes/<token>.npz`` (the driven states, the plans, the logged ego, the
other agents' boxes and types and the red connectors per 0.1 s step, for figures:
``episode_arrays``),
written atomically per episode, so a killed run continues at the first missing episode; then
``episodes.csv`` (one row per scene) and ``summary.json`` (means, infraction rates and the
closed-loop score, each with a seeded bootstrap 95 % interval, drift/scoring/evaluate.py).
Episodes run in ``workers`` spawn processes (libsumo holds one simulation per process).
"""

from __future__ import annotations

import csv
import io
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from drift.data.atomic import atomic_write_bytes, atomic_write_json
from drift.errors import DriftError

EPISODES = "episodes"
# how ``limit`` scenes are taken from a cache: its first N, or N spread evenly over its order.
# A cache's order follows its shards, and a shard holds one network, so the first 30 scenes of
# the cpu test split are all Berlin's (DRT); "spread" takes every (len / N)-th scene, a
# systematic sample that keeps each network's share (to one scene)
SELECTIONS = ("first", "spread")
# the per-episode numbers the summary averages (metrics.py names them)
SUMMARY_COLUMNS = (
    "score", "no_at_fault_collisions", "drivable_area_compliance",
    "driving_direction_compliance", "traffic_light_compliance", "ego_progress_m",
    "progress_ratio", "time_to_collision", "comfort",
)  # fmt: skip


def _episode(scenes_dir: str, token: str, spec: str, mode: str, seconds: float, seed: int,
             overrides: list[str], out: str, tracker: str | None = None,
             decision_hz: float = 2.0) -> str:  # fmt: skip
    """One episode in a worker: run, score, write its two files; returns the token."""
    import libsumo

    from drift.closed_loop.episode import run_episode, write_episode
    from drift.closed_loop.metrics import closed_loop_score, episode_metrics
    from drift.data.atomic import atomic_open
    from drift.data.cache import SceneCache

    start = time.perf_counter()
    cache = SceneCache(scenes_dir)
    planner = _planner(spec, seed, overrides)
    record = run_episode(cache, token, planner, mode, seconds, seed, tracker, decision_hz)
    metrics = episode_metrics(record, cache.map(cache.scene(token).map_name))
    metrics["score"] = closed_loop_score(metrics)
    summary = {"token": token, "planner": record.planner, "mode": mode, "seed": seed,
               "seconds": seconds, "tracker": record.tracker, "decision_hz": record.decision_hz,
               "end_reason": record.end_reason,
               "error": record.error, "steps": int(len(record.states) - 1),
               "sumo": libsumo.getVersion()[1], "wall_s": time.perf_counter() - start, **metrics}  # fmt: skip
    folder = Path(out) / EPISODES
    with atomic_open(folder / f"{token}.npz") as handle:
        np.savez(handle, states=record.states, plans=record.plans, human=record.human_states,
                 **episode_arrays(record))  # fmt: skip
    write_episode(folder / f"{token}.json", summary)  # last: an episode with it is done
    return token


def episode_arrays(record: Any) -> dict[str, np.ndarray]:
    """The others and the lights of an EpisodeRecord per 0.1 s step, flat for an ``.npz`` that
    loads without pickle: ``box_step`` (N,) int32 and ``boxes`` (N, 5) x, y, heading, length,
    width (box centre); ``box_kind`` (N,) int8, an index of drift.data.scene.AGENT_TYPES;
    ``red_step`` (M,) int32 and ``red_lane`` (M,) str, the red lane connectors of each
    step (metrics.py ``red_connectors``; every red connector of the map, not only the route's)."""
    from drift.data.scene import AGENT_TYPES

    box_step = [i for i, b in enumerate(record.boxes) for _ in b]
    rows = [[x[k] for k in ("x", "y", "heading", "length", "width")] for b in record.boxes
            for x in b]  # fmt: skip
    kinds = [AGENT_TYPES.index(x["type"]) for b in record.boxes for x in b]
    red_step = [i for i, red in enumerate(record.red_connectors) for _ in red]
    red_lane = [lane for red in record.red_connectors for lane in sorted(red)]
    return {
        "box_step": np.asarray(box_step, np.int32),
        "boxes": np.asarray(rows, np.float64).reshape(-1, 5),
        "box_kind": np.asarray(kinds, np.int8),
        "red_step": np.asarray(red_step, np.int32),
        "red_lane": np.asarray(red_lane, dtype=np.str_),
    }


def _crash_record(call: tuple, exit_code: int | None) -> None:
    """The episode file of an episode whose process died (a SUMO crash): no metrics, its end
    reason and exit code; summaries count it in end_reasons, not in the means."""
    from drift.closed_loop.episode import write_episode

    scenes_dir, token, spec, mode, seconds, seed, overrides, out, tracker, decision_hz = call
    write_episode(Path(out) / EPISODES / f"{token}.json", {
        "token": token, "planner": spec, "mode": mode, "seed": seed, "seconds": seconds,
        "tracker": tracker, "decision_hz": decision_hz, "end_reason": "simulator_crash",
        "error": f"the episode's process died (exit code {exit_code}): SUMO crashed",
    })  # fmt: skip


_PLANNERS: dict[tuple, Any] = {}  # a worker's planner, loaded once (a checkpoint takes seconds)


def _planner(spec: str, seed: int, overrides: list[str]) -> Any:
    from drift.closed_loop.planners import make_planner

    key = (spec, seed, tuple(overrides))
    if key not in _PLANNERS:
        _PLANNERS[key] = make_planner(spec, seed, overrides)
    return _PLANNERS[key]


def pick_scenes(tokens: list[str], limit: int | None, select: str = "first") -> list[str]:
    """``limit`` of ``tokens`` (all when None or 0) by ``select`` (SELECTIONS), in cache order."""
    if select not in SELECTIONS:
        raise DriftError(f"--select {select}: use one of {', '.join(SELECTIONS)}")
    if not limit or limit >= len(tokens):
        return list(tokens)
    if select == "first":
        return list(tokens[:limit])
    return [tokens[(i * len(tokens)) // limit] for i in range(limit)]


def run_closed_loop(
    scenes_dir: str | Path,
    planner: str,
    out: str | Path,
    mode: str = "reactive",
    seconds: float = 15.0,
    seed: int = 0,
    overrides: list[str] | None = None,
    workers: int = 1,
    limit: int | None = None,
    progress: bool = True,
    tracker: str | None = None,
    decision_hz: float = 2.0,
    select: str = "first",
) -> dict[str, Any]:
    """Every (or the first ``limit``) scene of the cache driven by ``planner``; the summary.
    ``tracker``: lqr | perfect, None for the planner's default (drift/closed_loop/track.py);
    ``decision_hz``: how often the planner is asked (episode.py DECISION_HZ; 2, NAVSIM's);
    ``select``: which ``limit`` scenes (:func:`pick_scenes`)."""
    from drift.closed_loop.episode import MODES, decision_steps
    from drift.closed_loop.isolate import isolated_map
    from drift.closed_loop.planners import make_planner
    from drift.data.cache import SceneCache
    from drift.executors.parallel import active, parallel_map

    if mode not in MODES:
        raise DriftError(f"--mode {mode}: use one of {', '.join(MODES)}")
    if not seconds > 0:
        raise DriftError(f"--seconds {seconds}: need a positive episode length")
    from drift.closed_loop.track import TRACKERS

    if tracker is not None and tracker not in TRACKERS:
        raise DriftError(f"--tracker {tracker}: use one of {', '.join(TRACKERS)}")
    decision_steps(decision_hz)  # a bad rate is one line before any episode
    from drift.closed_loop.episode import build_request

    cache = SceneCache(scenes_dir)
    if build_request(cache).get("source") != "synth":
        raise DriftError(f"{scenes_dir}: closed loop needs an embedded (synth) cache; NAVSIM's "
                         "logs cannot be re-simulated")  # fmt: skip
    make_planner(planner, seed, overrides)  # a bad planner is one line before any episode
    tokens = pick_scenes(cache.tokens, limit, select)
    out = Path(out)
    (out / EPISODES).mkdir(parents=True, exist_ok=True)
    pending = [t for t in tokens if not (out / EPISODES / f"{t}.json").exists()]
    waiting = set(pending)
    check_resumed(out, [t for t in tokens if t not in waiting],
                  {"mode": mode, "seconds": float(seconds), "seed": int(seed),
                   "decision_hz": float(decision_hz), "tracker": tracker})  # fmt: skip
    calls = [(str(Path(scenes_dir).resolve()), t, planner, mode, float(seconds), int(seed),
              list(overrides or []), str(out.resolve()), tracker, float(decision_hz))
             for t in pending]  # fmt: skip
    with tqdm(total=len(tokens), initial=len(tokens) - len(pending), desc=f"episodes {planner}",
              unit="episode", disable=not progress) as bar:  # fmt: skip
        if str(active().kind) == "local":  # a SUMO crash ends its episode, not the run
            for i, kind, value in isolated_map(_episode, calls, workers):
                if kind == "crash":
                    _crash_record(calls[i], value)
                bar.update(1)
        else:  # Ray retries a task whose worker died; SLURM array tasks fail on their own
            for _ in parallel_map(_episode, calls, workers, name="closed-loop"):
                bar.update(1)
    return write_summary(out, tokens, planner, mode, seconds, seed)


def check_resumed(out: Path, tokens: list[str], asked: dict[str, Any]) -> None:
    """A resumed run's episode files were driven as this run asks (mode, seconds, seed, decision
    rate, and the tracker where both name one), or a one-line DriftError: a run is never
    silently summarised over episodes of other settings."""
    for token in tokens:
        path = out / EPISODES / f"{token}.json"
        try:
            held = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise DriftError(f"{path}: unreadable episode file ({exc}); delete it to rerun "
                             "the episode") from None  # fmt: skip
        held.setdefault("decision_hz", 2.0)  # a file from before the key was planned at 2 Hz
        for key, value in asked.items():
            if key == "tracker" and (value is None or held.get(key) is None):
                continue  # None: the planner's default, which the episode file resolved
            if held.get(key) != value:
                raise DriftError(
                    f"{path}: an episode driven with {key}={held.get(key)!r}, this run asks "
                    f"{value!r}; use another --out or delete {out / EPISODES}"
                )


def write_summary(out: Path, tokens: list[str], planner: str, mode: str, seconds: float,
                  seed: int) -> dict[str, Any]:  # fmt: skip
    """episodes.csv and summary.json from the episode files of ``tokens``."""
    from drift.scoring.evaluate import bootstrap_ci

    rows = [json.loads((out / EPISODES / f"{t}.json").read_text()) for t in tokens]
    columns = ["token", "end_reason", *SUMMARY_COLUMNS, "first_infraction_s"]
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow(["" if row.get(c) is None else row.get(c) for c in columns])
    atomic_write_bytes(out / "episodes.csv", buffer.getvalue().encode())
    summary: dict[str, Any] = {"planner": planner, "mode": mode, "seconds": seconds,
                               "seed": seed, "episodes": len(rows),
                               # a crashed episode's file names no tracker (None: the
                               # planner's default, resolved only where the planner loads)
                               "trackers": sorted({str(r["tracker"]) for r in rows
                                                   if r.get("tracker") is not None}),
                               # an episode from before the key was planned at 2 Hz
                               "decision_hz": sorted({float(r.get("decision_hz", 2.0))
                                                      for r in rows})}  # fmt: skip
    for column in SUMMARY_COLUMNS:
        values = np.asarray([r[column] for r in rows if r.get(column) is not None], float)
        low, high = bootstrap_ci(values)
        summary[column] = {"mean": float(values.mean()) if len(values) else None,
                           "ci95": [low, high], "n": int(len(values))}  # fmt: skip
    scored = [r for r in rows if r.get("score") is not None]  # a crashed episode has no metrics
    infraction = np.asarray([r.get("first_infraction_s") is not None for r in scored], float)
    low, high = bootstrap_ci(infraction)
    summary["infraction_rate"] = {"mean": float(infraction.mean()) if len(scored) else None,
                                  "ci95": [low, high], "n": len(scored)}  # fmt: skip
    summary["end_reasons"] = {k: sum(r["end_reason"] == k for r in rows)
                              for k in sorted({r["end_reason"] for r in rows})}  # fmt: skip
    atomic_write_json(out / "summary.json", summary)
    return summary
