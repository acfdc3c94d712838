"""Throughput of the PDM scorer: reference path against the fast path (``drift-bench scorer``).

:func:`bench_scorer` times, on the same scenes, the reference path (``score_v1`` + ``score_v2``
scene by scene) and the fast path (:func:`drift.scoring.fast.score_versions` on chunks of
scenes, in one process and in a process pool), checks that both give the same results on the
scenes the reference was timed on, and names the machine.

The pool's workers receive the metric caches once, before the clock starts, so the timing is
scoring throughput (what a cache-reading evaluation pays on top is not counted on either side).
"""

from __future__ import annotations

import math
import os
import platform
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from drift.data.workers import worker_pool
from drift.errors import ConfigError
from drift.scoring.metric_cache import MetricCache
from drift.scoring.reference.pdm_score import Result

VERSIONS = ("v1", "v2")
EXACT_TOLERANCE = 1e-9  # EP and score; the 0 / 0.5 / 1 metrics and the indices must be equal


def machine() -> dict[str, Any]:
    """The machine the numbers come from."""
    processor = platform.processor()
    model = ""
    try:
        with open("/proc/cpuinfo") as handle:
            model = next(
                (line.split(":", 1)[1].strip() for line in handle if line.startswith("model name")),
                "",
            )
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count() or 1
    return {
        "processor": processor or platform.machine(),
        "cpu_model": model,
        "cpu_count": os.cpu_count(),
        "usable_cpus": usable,
        "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None,
        "python": platform.python_version(),
        "numpy": np.__version__,
    }


def results_differ(fast: Result, reference: Result) -> list[str]:
    """The fields where a fast result and a reference result disagree (empty: identical)."""
    bad = []
    for key in sorted(set(fast.metrics) | set(reference.metrics)):
        a, b = fast.metrics.get(key, math.nan), reference.metrics.get(key, math.nan)
        tol = EXACT_TOLERANCE if key == "ego_progress" else 0.0
        if not (abs(a - b) <= tol or (math.isnan(a) and math.isnan(b))):
            bad.append(key)
    for name, tol in (("score", EXACT_TOLERANCE), ("raw_progress_m", EXACT_TOLERANCE)):
        a, b = getattr(fast, name), getattr(reference, name)
        if not (abs(a - b) <= tol or (math.isnan(a) and math.isnan(b))):
            bad.append(name)
    for name in ("collision_time_idx", "ttc_time_idx"):
        if getattr(fast, name) != getattr(reference, name):
            bad.append(name)
    return bad


def _reference(caches: dict[str, Sequence[MetricCache]], poses: np.ndarray, n: int) -> dict:
    from drift.scoring.reference.pdm_score import score_v1, score_v2

    out: dict[str, list[Result]] = {v: [] for v in caches}
    for i in range(n):
        for version, items in caches.items():
            scorer = score_v1 if version == "v1" else score_v2
            out[version].append(scorer(items[i], poses[i]))
    return out


def _fast(
    caches: dict[str, Sequence[MetricCache]],
    poses: np.ndarray,
    lo: int,
    hi: int,
    chunk: int,
    solver: str,
) -> dict[str, list[Result]]:
    from drift.scoring.fast import score_versions

    out: dict[str, list[Result]] = {v: [] for v in caches}
    for start in range(lo, hi, chunk):
        stop = min(start + chunk, hi)
        part = score_versions(
            {v: (list(items[start:stop]), poses[start:stop]) for v, items in caches.items()},
            solver=solver,
        )
        for v in caches:
            out[v].extend(part[v])
    return out


_WORKER: dict[str, Any] = {}


def _worker_init(
    caches: dict[str, Sequence[MetricCache]], poses: np.ndarray, chunk: int, solver: str
) -> None:
    _WORKER.update(caches=caches, poses=poses, chunk=chunk, solver=solver)
    _fast(caches, poses, 0, min(2, len(poses)), chunk, solver)  # warm-up: imports, caches


def _worker_run(bounds: tuple[int, int]) -> tuple[float, list[tuple[float, ...]]]:
    """(CPU seconds, scores) of scenes lo … hi − 1."""
    lo, hi = bounds
    cpu = time.process_time()
    out = _fast(_WORKER["caches"], _WORKER["poses"], lo, hi, _WORKER["chunk"], _WORKER["solver"])
    return time.process_time() - cpu, [tuple(out[v][i].score for v in out) for i in range(hi - lo)]


def _rate(n: int, seconds: float) -> float:
    return n / seconds if seconds > 0 else math.inf


def bench_scorer(
    caches: dict[str, Sequence[MetricCache]],
    poses: np.ndarray,
    repeats: int = 3,
    workers: Sequence[int] = (1, 2),
    reference_limit: int | None = 50,
    chunk: int = 64,
    solver: str = "pinv",
    repeat_to: int | None = None,
) -> dict[str, Any]:
    """Time the reference and the fast path on the same scenes.

    caches: {"v1": [N caches], "v2": [N caches]} (either key may be absent; scene i of one
    version is scene i of the other); poses (N, 8, 3) the agent's local poses per scene; repeats:
    the fast timings keep the best of this many runs; workers: process counts for the fast path
    (1 = in this process); reference_limit: the reference is timed (once, it is slow) on the first
    min(N, reference_limit) scenes, which are also checked for agreement; chunk: scenes per
    ``score_versions`` call. Rates count a scene as scored once all its versions are.
    repeat_to: time a set of this many scenes made of the given ones repeated in order (a
    navtest-size set, 12,146 scenes, from a smaller cache); every chunk then holds distinct
    scenes (chunk <= the number of distinct scenes, checked), so nothing one repeat computed is
    reused by another: no state is kept between ``score_versions`` calls.
    """
    caches = {v: list(caches[v]) for v in VERSIONS if v in caches}
    if not caches:
        raise ValueError("no caches to score")
    poses = np.asarray(poses, dtype=np.float64)
    n = len(poses)
    if any(len(items) != n for items in caches.values()):
        raise ValueError("every version needs one cache per trajectory")
    distinct = n
    if repeat_to is not None:
        if repeat_to < n or chunk > n:
            raise ConfigError(
                f"--repeat-to {repeat_to}: needs at least the {n} scenes given and --chunk at "
                f"most {n} (got {chunk}), so that every chunk holds distinct scenes"
            )
        order = np.arange(repeat_to) % n
        caches = {v: [items[i] for i in order] for v, items in caches.items()}
        poses, n = poses[order], repeat_to
    n_ref = n if reference_limit is None else min(n, reference_limit)
    report: dict[str, Any] = {
        "machine": machine(),
        "versions": list(caches),
        "scenes": n,
        "distinct_scenes": distinct,
        "solver": solver,
        "chunk": chunk,
        "repeats": repeats,
    }

    _fast(caches, poses, 0, min(n, chunk), chunk, solver)  # warm-up (imports, operator caches)
    started, cpu = time.perf_counter(), time.process_time()
    reference = _reference(caches, poses, n_ref)
    seconds, cpu = time.perf_counter() - started, time.process_time() - cpu
    report["reference"] = {
        "scenes": n_ref,
        "seconds": seconds,
        "cpu_seconds": cpu,
        "scenes_per_s": _rate(n_ref, seconds),
        "scenes_per_cpu_s": _rate(n_ref, cpu),
    }

    fast_runs = []
    for _ in range(max(1, repeats)):
        started, cpu = time.perf_counter(), time.process_time()
        fast = _fast(caches, poses, 0, n, chunk, solver)
        fast_runs.append((time.perf_counter() - started, time.process_time() - cpu))
    mismatches = []
    for v in caches:
        for i in range(n_ref):
            bad = results_differ(fast[v][i], reference[v][i])
            if bad:
                mismatches.append({"version": v, "scene": i, "fields": bad})
    report["agreement"] = {"checked": n_ref * len(caches), "mismatches": mismatches}

    runs: dict[str, dict[str, Any]] = {}
    for count in workers:
        if count <= 1:
            seconds, cpu = min(fast_runs)
        else:
            seconds, cpu = _pool_seconds(caches, poses, count, repeats, chunk, solver)
        runs[str(count)] = {
            "workers": count,
            "seconds": seconds,
            "cpu_seconds": cpu,
            "scenes_per_s": _rate(n, seconds),
            "scenes_per_cpu_s": _rate(n, cpu),
            "ms_per_scene": 1e3 * seconds / n if n else math.nan,
            "speedup": _rate(n, seconds) / report["reference"]["scenes_per_s"],
        }
    report["fast"] = runs
    report["load_average_end"] = os.getloadavg() if hasattr(os, "getloadavg") else None
    return report


def _pool_seconds(
    caches: dict[str, list[MetricCache]],
    poses: np.ndarray,
    count: int,
    repeats: int,
    chunk: int,
    solver: str,
) -> tuple[float, float]:
    """Best (wall seconds, summed worker CPU seconds) of ``repeats`` runs over a pool."""
    n = len(poses)
    # equal parts of at most `chunk` scenes, a multiple of `count` of them: balanced workers
    parts = math.ceil(max(1, math.ceil(n / chunk)) / count) * count
    edges = np.linspace(0, n, parts + 1).round().astype(int)
    bounds = [(int(lo), int(hi)) for lo, hi in zip(edges[:-1], edges[1:], strict=True) if hi > lo]
    best = (math.inf, math.inf)
    # stops on Ctrl-C / SIGTERM (drift/data/workers.py); spawn: the timing starts from clean
    # interpreters
    with worker_pool(count, _worker_init, (caches, poses, chunk, solver)) as pool:
        list(pool.map(_worker_run, [(0, min(n, 1))] * count))  # every worker started and warm
        for _ in range(max(1, repeats)):
            started = time.perf_counter()
            cpu = sum(part[0] for part in pool.map(_worker_run, bounds))
            best = min(best, (time.perf_counter() - started, cpu))
    return best


def format_report(report: dict[str, Any]) -> str:
    """Human-readable summary of :func:`bench_scorer`'s report."""
    m = report["machine"]
    name = m["cpu_model"] or m["processor"]

    def load(values: Any) -> str:
        return "/".join(f"{x:.2f}" for x in values) if values else "n/a"

    lines = [
        f"machine: {name} ({m['processor']}), cpu_count {m['cpu_count']}, usable "
        f"{m['usable_cpus']}; load average (1/5/15 min) {load(m['load_average'])} before, "
        f"{load(report.get('load_average_end'))} after",
        f"scenes: {report['scenes']} scored with {' + '.join(report['versions'])}; "
        f"solver {report['solver']}, chunk {report['chunk']}, best of {report['repeats']}",
    ]
    distinct = report.get("distinct_scenes", report["scenes"])
    if distinct != report["scenes"]:
        lines.append(
            f"(a synthetic set: the cache's {distinct} scenes repeated in order to "
            f"{report['scenes']}; each chunk holds distinct scenes)"
        )
    for run in report["fast"].values():
        lines.append(
            f"fast path  {run['workers']:2d} process(es): {run['seconds']:8.2f} s wall for all "
            f"{report['scenes']} scenes, {run['cpu_seconds']:.2f} CPU-s"
        )
    ref = report["reference"]
    lines.append(
        f"reference path  1 process : {ref['scenes_per_s']:8.1f} scenes/s "
        f"({1e3 * ref['seconds'] / max(ref['scenes'], 1):7.2f} ms/scene, {ref['scenes']} scenes; "
        f"{ref['scenes_per_cpu_s']:.1f} scenes per CPU-second)"
    )
    for run in report["fast"].values():
        lines.append(
            f"fast path  {run['workers']:2d} process(es): {run['scenes_per_s']:8.1f} scenes/s "
            f"({run['ms_per_scene']:7.2f} ms/scene)  ×{run['speedup']:.1f} vs reference; "
            f"{run['scenes_per_cpu_s']:.1f} scenes per CPU-second"
        )
    lines.append(
        "(scenes/s is wall-clock on this machine as loaded; scenes per CPU-second is what one "
        "otherwise idle core would do)"
    )
    agreement = report["agreement"]
    lines.append(
        f"agreement on the reference scenes: {agreement['checked'] - len(agreement['mismatches'])}"
        f"/{agreement['checked']} results identical"
    )
    for bad in agreement["mismatches"][:10]:
        lines.append(
            f"  MISMATCH {bad['version']} scene {bad['scene']}: {', '.join(bad['fields'])}"
        )
    return "\n".join(lines)
