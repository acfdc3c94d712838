"""Build a scene cache from any registered source: planned shards, a process pool, resume.

The same request always yields the same content hash, whatever the worker count: each shard
is an independent, seeded job, written atomically, and skipped on rerun once it verifies.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tqdm import tqdm

from drift.data.atomic import atomic_write_json, remove_stale_temps
from drift.data.cache import SceneCache
from drift.data.cache_writer import CacheWriter
from drift.data.stages import add, stage, take
from drift.errors import DriftError
from drift.registry import SOURCES

Hook = Callable[[Any, Any, dict[str, Any]], bool]  # f(scene, layers, config) -> keep


def hook_name(hook: Hook | None) -> str | None:
    """``"package.module:function"``: how build.json and the manifest record a hook (the
    function itself travels to spawn workers, pickled by reference)."""
    return None if hook is None else f"{hook.__module__}:{hook.__qualname__}"


def recorded_config(hook: Hook | None, config: dict[str, Any] | None) -> dict[str, Any] | None:
    """The hook config as build.json and the manifest record it: without the keys the hook
    declares in ``execution_keys`` (how it computes, never what: e.g. a fast or a reference
    implementation of the same fields), so switching one does not make a cache another request."""
    if config is None:
        return None
    skip = set(getattr(hook, "execution_keys", ()))
    return {k: v for k, v in config.items() if k not in skip}


def _run_job(
    source_name: str,
    job: Any,
    out: str,
    annotate: Hook | None = None,
    annotate_config: dict | None = None,
    source_config: dict | None = None,
) -> tuple[int, dict[str, float]]:
    """Worker: build one shard and write it (each worker writes its own files atomically);
    returns its scene count and the seconds this process spent per stage (drift.data.stages)."""
    take()  # what this process timed before (another build in the same process) is not ours
    source = SOURCES.create(source_name)
    keep = None
    if annotate is not None:
        hook = annotate

        def keep(scene: Any, layers: Any) -> bool:
            return hook(scene, layers, annotate_config or {})

    scenes, images, stats = source.build_shard(job, keep)
    with stage("write"):
        writer = CacheWriter(out)
        for name in sorted({s.map_name for s in scenes}):  # sources that find maps per shard
            if not writer.map_done(name):
                writer.write_map(source.map_layers(name, source_config or {}))
        writer.write_shard(job.index, scenes, images, stats)
    return len(scenes), take()


def build_cache(
    source_name: str,
    split: str,
    count: int,
    seed: int,
    out: str | Path,
    image_width: int,
    source_config: dict[str, Any],
    workers: int = 1,
    progress: bool = True,
    annotate: Hook | None = None,
    annotate_config: dict[str, Any] | None = None,
    timings: dict[str, float] | None = None,
) -> dict[str, Any]:
    """Build (or resume, or confirm) the cache at ``out``; returns its manifest.

    ``annotate`` is a hook ``f(scene, layers, annotate_config) -> keep`` run on every cut scene
    (metric-cache fields, curation): a module-level function, so it pickles to spawn workers.
    drift/experiments/splits.py passes the scorer's; this module names no scorer.
    ``timings``, when given, receives the seconds per stage (drift.data.stages) summed over
    this process and the workers (drift-bench build prints their shares).
    """
    take()  # this process's stages count from here
    timings = {} if timings is None else timings
    source = SOURCES.create(source_name)
    open_count = getattr(source, "open_count", False)  # navsim: the scene filter decides
    if count < 1 and not open_count:
        raise DriftError(f"--scenes {count}: need at least 1 scene")
    if workers < 1:
        raise DriftError(f"--workers {workers}: need at least 1")
    out = Path(out)
    request = {
        "source": source_name,
        "split": split,
        "seed": seed,
        "requested": count,
        "image_width": image_width,
        "source_config": source_config,
        "annotate": hook_name(annotate),
        "annotate_config": recorded_config(annotate, annotate_config),
    }
    if hasattr(source, "software"):  # e.g. synth's SUMO version: part of what the scenes are
        request["software"] = source.software()
    request_path = out / "build.json"
    if request_path.exists():
        _check_same_request(out, request)
        if (out / "manifest.json").exists():
            # make's rule: a finished cache counts as done only while it verifies; a rerun
            # rebuilds what fails (a shard or map missing, truncated, altered; a marker or the
            # manifest that disagrees with the shards) and rewrites the manifest
            problems = _finished_problems(out)
            if not problems:
                return SceneCache(out).manifest
            print(
                f"{out}: {len(problems)} problem(s) found, rebuilding what fails: {problems[0]}",
                file=sys.stderr,
            )
            (out / "manifest.json").unlink()  # an interrupted repair reads as interrupted
    elif out.exists() and any(out.iterdir()):
        raise DriftError(f"{out}: exists and is not a scene cache build; choose an empty --out")
    with stage("setup"):
        jobs = source.plan(split, count, seed, image_width, source_config)
    atomic_write_json(request_path, request)
    writer = CacheWriter(out)
    for folder in (out, out / "shards", out / "maps"):  # what a killed build was writing
        remove_stale_temps(folder)
    networks = {n for job in jobs for n in (job.network, *getattr(job, "fallbacks", ()))}
    _write_maps(source, writer, networks, source_config)
    # a shard is redone when it fails verification, or when a map its scenes use does (sources
    # that find their maps per shard rewrite them only from the shard)
    pending = [
        job
        for job in jobs
        if not writer.shard_done(job.index)
        or not all(writer.map_done(name) for name in writer.shard_maps(job.index))
    ]
    done_scenes = sum(writer.shard_count(job.index) for job in jobs if job not in pending)
    bar = tqdm(
        total=count or None,
        initial=done_scenes,
        desc=f"build {split}",
        unit="scene",
        disable=not progress,
    )
    try:
        shard_args = (annotate, annotate_config, timings, source_config)
        _run_pending(source_name, pending, str(out), workers, bar, *shard_args)
    finally:
        bar.close()
    header = {
        k: request[k]
        for k in (
            "source",
            "split",
            "seed",
            "image_width",
            "source_config",
            "annotate",
            "annotate_config",
            "software",
        )
        if k in request
    }
    with stage("write"):
        manifest = writer.finalize(header, len(jobs))
    if hasattr(source, "after_build"):
        built = set(SceneCache(out).tokens)
        failed = {p["token"] for p in writer.problems(len(jobs)) if p.get("token")}
        extra = source.after_build(split, source_config, built, failed)
        if extra:
            manifest = writer.finalize(header, len(jobs), extra)
    add(timings, take())
    return manifest


def _check_same_request(out: Path, request: dict) -> None:
    """A DriftError unless ``out/build.json`` holds ``request`` (a build.json from before the
    ``software`` key counts as built with this software)."""
    try:
        previous = json.loads((out / "build.json").read_text())
    except ValueError:
        previous = None
    if isinstance(previous, dict) and "software" in request and "software" not in previous:
        previous = {**previous, "software": request["software"]}
    if previous != request:
        raise DriftError(
            f"{out}: holds a build of another request ({_diff(previous, request)}); "
            "use another --out or delete the directory"
        )


def _write_maps(source: Any, writer: CacheWriter, networks: set, config: dict) -> None:
    """The maps the planned shards use that are not written (and verified) yet."""
    for name in sorted(n for n in networks if n is not None):
        if not writer.map_done(name):
            with stage("setup"):
                layers = source.map_layers(name, config)
            with stage("write"):
                writer.write_map(layers)


def _finished_problems(out: Path) -> list[str]:
    """What fails verification in the finished cache at ``out`` ([] when it verifies)."""
    try:
        return SceneCache(out).verify()
    except DriftError as exc:  # the manifest or a marker does not even open
        return [str(exc)]


def _run_pending(
    source_name: str,
    pending: list,
    out: str,
    workers: int,
    bar: tqdm,
    annotate: Hook | None,
    annotate_config: dict | None,
    timings: dict[str, float],
    source_config: dict,
) -> None:
    """The pending shards on the active executor (drift/executors/parallel.py): in this process
    (local, one worker or one shard), in a spawn pool (libsumo runs one simulation per process
    and must not inherit a forked one) that stops on Ctrl-C and SIGTERM (drift/data/workers.py),
    as Ray tasks or as a SLURM job array. Finished shards are kept, a shard in progress is lost,
    never half-written (its files are atomic and the next run removes its temp files). Each
    shard's stage seconds are added to ``timings``."""
    from drift.executors.parallel import active, parallel_map

    add(timings, take())  # this process's stages so far: an inline shard starts a new count
    # longest first (Graham's LPT rule, 1969): a costly shard started last would leave the other
    # workers idle at the end; the order changes no result (each shard is its own seeded job).
    # In this process (local, one worker) the shards keep their plan order.
    cost = getattr(SOURCES.create(source_name), "job_cost", None)
    if cost is not None and len(pending) > 1 and (workers > 1 or str(active().kind) != "local"):
        pending = sorted(pending, key=lambda job: -cost(job))  # stable: plan order among equals
    # absolute: a Ray or SLURM worker on another host does not start in this directory
    out = str(Path(out).resolve())
    calls = [(source_name, job, out, annotate, annotate_config, source_config) for job in pending]
    for _, (built, seconds) in parallel_map(_run_job, calls, workers, name="drift-build"):
        bar.update(built)
        add(timings, seconds)


def _diff(previous: dict | None, request: dict) -> str:
    if not isinstance(previous, dict):
        return "unreadable build.json"
    keys = [k for k in request if previous.get(k) != request.get(k)]
    return ", ".join(
        f"{k}: {previous.get(k)!r} vs {request.get(k)!r}" for k in keys if k != "source_config"
    ) or ("source config differs")
