"""``drift-bench build``: time a scene-cache build and say where its time goes.

The build runs as ``drift-data build`` does (the profile's source config, the scorer's curation
hook on the splits that get it) into a temporary directory, then the directory is removed. The
figures: wall and CPU seconds, scenes per second, seconds per 1,000 scenes, peak RSS of this
process and of the largest child (a worker, duarouter), SUMO simulations run, and the seconds and
share of each stage (drift/data/stages.py: timers the build fills, summed over its processes; with
several workers a share is of their summed time, not of the wall).
"""

from __future__ import annotations

import json
import resource
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from drift.data.stages import STAGES
from drift.errors import DriftError


def _peak_rss_mb() -> dict[str, float]:
    """Peak RSS of this process and of its largest waited-for child (Linux: ru_maxrss in KiB)."""
    scale = 1 / 1024 if sys.platform != "darwin" else 1 / 2**20  # macOS reports bytes
    return {
        "self": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * scale,
        "largest_child": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * scale,
    }


def _cpu_s() -> float:
    """CPU seconds (user + system) of this process and its waited-for children so far."""
    own, children = (
        resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
    )
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def bench_build(
    scenes: int,
    split: str,
    workers: int = 1,
    source: str = "synth",
    profile: str = "cpu",
    seed: int = 0,
    overrides: list[str] | None = None,
) -> dict[str, Any]:
    """Build ``scenes`` scenes of ``split`` in a temporary directory; return the report."""
    from omegaconf import OmegaConf

    from drift.config import load_config
    from drift.data.build import build_cache
    from drift.experiments.splits import annotation_hook
    from drift.scoring.bench import machine

    if scenes < 1:
        raise DriftError(f"--scenes {scenes}: need at least 1 scene")
    cfg = load_config(profile, [f"data.source={source}", *(overrides or [])])
    source_config = OmegaConf.to_container(cfg.data[cfg.data.source], resolve=True)
    annotate, annotate_config = annotation_hook(cfg, split)
    timings: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="drift-bench-build-") as tmp:
        out = Path(tmp) / "cache"
        start, cpu = time.perf_counter(), _cpu_s()
        manifest = build_cache(
            cfg.data.source, split, scenes, seed, out, cfg.data.image_width, source_config,
            workers, False, annotate, annotate_config, timings,
        )  # fmt: skip
        wall, cpu = time.perf_counter() - start, _cpu_s() - cpu
        markers = [json.loads(p.read_text()) for p in sorted((out / "shards").glob("*.json"))]
    simulations = sum(m.get("stats", {}).get("simulations", 0) for m in markers)
    staged = sum(timings.values())
    return {
        "machine": machine(),
        "source": cfg.data.source,
        "profile": profile,
        "split": split,
        "seed": seed,
        "workers": workers,
        "curated": annotate is not None,
        "scenes": manifest["count"],
        "shards": len(manifest["shards"]),
        "simulations": simulations,
        "candidates": manifest["selection"]["candidates"],
        "content_hash": manifest["content_hash"],
        "wall_s": wall,
        "cpu_s": cpu,  # this process and its workers / duarouter: less load-dependent than wall
        "scenes_per_s": manifest["count"] / wall,
        "s_per_1000_scenes": 1000 * wall / manifest["count"],
        "peak_rss_mb": _peak_rss_mb(),
        "stage_s": {name: timings.get(name, 0.0) for name in STAGES},
        "stage_share": {
            name: (timings.get(name, 0.0) / staged if staged else 0.0) for name in STAGES
        },
        "staged_s": staged,
    }


def format_build(report: dict[str, Any]) -> str:
    """The report as lines for a terminal."""
    m = report["machine"]
    rss = report["peak_rss_mb"]
    lines = [
        f"drift-bench build: {report['scenes']} {report['split']} scenes ({report['source']}, "
        f"profile {report['profile']}, seed {report['seed']}, {report['workers']} worker(s), "
        f"{'curated' if report['curated'] else 'not curated'})",
        f"  wall {report['wall_s']:.1f} s, {report['scenes_per_s']:.2f} scenes/s, "
        f"{report['s_per_1000_scenes']:.0f} s per 1,000 scenes; CPU {report['cpu_s']:.1f} s "
        "(this process and its children)",
        f"  {report['shards']} shard(s), {report['simulations']} SUMO simulation(s), "
        f"{report['candidates']} candidate scenes",
        f"  peak RSS: this process {rss['self']:.0f} MB, largest child {rss['largest_child']:.0f} MB",
        f"  stages (summed over processes, {report['staged_s']:.1f} s):",
    ]
    for name in STAGES:
        seconds, share = report["stage_s"][name], report["stage_share"][name]
        lines.append(f"    {name:<9} {seconds:8.1f} s  {100 * share:5.1f} %")
    lines += [
        f"  content hash {report['content_hash']}",
        f"  machine: {m['cpu_model'] or m['processor']}, {m['usable_cpus']} usable of "
        f"{m['cpu_count']} CPUs, load average {m['load_average']}",
    ]
    return "\n".join(lines)
