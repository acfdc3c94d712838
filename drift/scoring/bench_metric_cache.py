"""``drift-bench metric-cache``: the build-time metric cache of a scene cache's scenes, ours (fast
PDM-Closed) against the reference path, timed in one run on the same scenes.

Per scene the metric cache is what NAVSIM's ``MetricCacheProcessor`` computes (navsim.md §3.5):
PDM-Closed (route correction, drivable map, centerline, forecast, 15 proposals simulated and
scored, the winner extended) and the scorer's metric cache of the version (10 Hz observation,
drivable map in NAVSIM's order, :func:`drift.scoring.metric_cache.from_scene`). One PDM-Closed
run gives both references (v1-ranked and v2-ranked, navsim.md §3.14 step 7), so the v1 figure is
PDM-Closed + the v1 metric cache and the v2 figure PDM-Closed + the v2 metric cache; NAVSIM runs
PDM-Closed once per version (:data:`NAVSIM_MS_PER_SCENE`).

Every scene is computed by both paths, one after the other (the order alternating, so both see
the same background load; the stored PDM-Closed fields are not read), and the results compared
field by field; both paths are warmed up on the first scene first (the map's spatial index),
untimed.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np

from drift.errors import DriftError

# issue 15 (measured against NAVSIM's own code, 60 scenes, 2-core AMD EPYC, one process):
# NAVSIM's metric cache per scene, v1.1 (PDM-Closed ranked by PDMS) and v2 (ranked by EPDMS)
NAVSIM_MS_PER_SCENE = {"v1": 609.0, "v2": 1168.0}
FIELDS = ("states", "states_v2", "centerline")


def _agree(a: Any, b: Any) -> list[str]:
    """The PDM-Closed result fields that differ (exact comparison)."""
    bad = [f for f in FIELDS if not np.array_equal(getattr(a, f), getattr(b, f))]
    bad += [f for f in ("route_lane_ids", "route_roadblock_ids") if getattr(a, f) != getattr(b, f)]
    return bad


def _first_scenes(path: str, limit: int | None) -> tuple[Any, list[str], list[Any]]:
    """(cache, tokens, scenes) of the first ``limit`` scenes (all by default) of ``path``."""
    from drift.data.cache import SceneCache

    if not Path(path).exists():
        raise DriftError(f"{path}: no such scene cache")
    cache = SceneCache(path)
    tokens = cache.tokens[:limit] if limit is not None else cache.tokens
    if not tokens:
        raise DriftError(f"{path}: no scenes")
    return cache, tokens, [cache.scene(t) for t in tokens]


def run_metric_cache_bench(
    path: str, limit: int | None = None, versions: tuple[str, ...] = ("v1", "v2")
) -> dict[str, Any]:
    """Time ours and the reference metric cache on the scenes of the cache at ``path``."""
    from drift.scoring.bench import machine
    from drift.scoring.curation import PDM_CLOSED, pdm_closed_inputs, store_pdm_closed
    from drift.scoring.metric_cache import from_scene

    cache, tokens, scenes = _first_scenes(path, limit)
    inputs = [(cache.map(s.map_name), pdm_closed_inputs(s)) for s in scenes]
    for impl in ("reference", "fast"):  # warm-up: the map's spatial index, imports
        PDM_CLOSED[impl](inputs[0][0], *inputs[0][1])
    impls = ("reference", "fast")
    seconds = {impl: {"pdm_closed": 0.0, **{v: 0.0 for v in versions}} for impl in impls}
    results: dict[str, list] = {impl: [] for impl in impls}
    # scene by scene, the two paths one after the other (order alternating): both see the same
    # background load, which on a shared machine drifts over a run
    for k, (scene, (layers, args)) in enumerate(zip(scenes, inputs, strict=True)):
        for impl in impls if k % 2 == 0 else impls[::-1]:
            spent = seconds[impl]
            start = time.perf_counter()
            result = PDM_CLOSED[impl](layers, *args)
            spent["pdm_closed"] += time.perf_counter() - start
            copy = dataclasses.replace(scene, extras=dict(scene.extras))
            store_pdm_closed(copy, result)
            for v in versions:
                start = time.perf_counter()
                from_scene(copy, layers, v)
                spent[v] += time.perf_counter() - start
            results[impl].append(result)
    disagree = {}
    for token, ref, fast in zip(tokens, results["reference"], results["fast"], strict=True):
        bad = _agree(ref, fast)
        if bad:
            disagree[token] = bad
    n = len(tokens)
    rows = {}
    for v in versions:
        ms = {impl: 1000 * (s["pdm_closed"] + s[v]) / n for impl, s in seconds.items()}
        rows[v] = {
            "ours_ms": ms["fast"],
            "reference_ms": ms["reference"],
            "navsim_ms": NAVSIM_MS_PER_SCENE[v],
            "ours_scenes_per_s": 1000 / ms["fast"],
            "reference_scenes_per_s": 1000 / ms["reference"],
            "speedup_vs_reference": ms["reference"] / ms["fast"],
            "speedup_vs_navsim": NAVSIM_MS_PER_SCENE[v] / ms["fast"],
        }
    return {
        "scenes": n,
        "path": str(path),
        "pdm_closed_ms": {impl: 1000 * s["pdm_closed"] / n for impl, s in seconds.items()},
        "versions": rows,
        "disagree": disagree,
        "machine": machine(),
    }


def _same_fields(a: dict, b: dict) -> bool:
    if a.keys() != b.keys():
        return False
    for key, value in a.items():
        other = b[key]
        if isinstance(value, np.ndarray):
            if not np.array_equal(value, other):
                return False
        elif value != other:
            return False
    return True


def run_curation_bench(
    path: str, curation: dict[str, Any], limit: int | None = None
) -> dict[str, Any]:
    """Time the build's curation hook (:func:`drift.scoring.curation.annotate`: metric-cache
    fields, human and constant-velocity scores, keep or drop) on every scene of an uncurated
    cache taken as a candidate, with ``pdm_closed`` fast and reference; check both keep the same
    scenes with the same fields, and count the candidates whose human fails NC, DAC or TTC (what
    a filter before PDM-Closed could save)."""
    from drift.scoring.bench import machine
    from drift.scoring.curation import annotate

    cache, tokens, scenes = _first_scenes(path, limit)
    configs = {
        impl: dict(curation, enabled=True, pdm_closed=impl) for impl in ("reference", "fast")
    }
    layers0 = cache.map(scenes[0].map_name)
    for config in configs.values():  # warm-up, untimed
        annotate(dataclasses.replace(scenes[0], extras=dict(scenes[0].extras)), layers0, config)
    seconds = {impl: 0.0 for impl in configs}
    outcome: dict[str, list] = {impl: [] for impl in configs}
    for scene in scenes:
        layers = cache.map(scene.map_name)
        for impl, config in configs.items():
            copy = dataclasses.replace(scene, extras=dict(scene.extras))
            start = time.perf_counter()
            kept = annotate(copy, layers, config)
            seconds[impl] += time.perf_counter() - start
            outcome[impl].append((kept, copy.extras))
    differ = [
        t
        for t, (kr, er), (kf, ef) in zip(tokens, outcome["reference"], outcome["fast"], strict=True)
        if kr != kf or (kr and not _same_fields(er, ef))
    ]
    n = len(tokens)
    kept = sum(k for k, _ in outcome["reference"])
    # the candidates whose human fails NC, DAC or TTC: the only drops known before PDM-Closed
    scores = [extras.get("curation_scores") for _, extras in outcome["reference"]]
    human_failed = sum(
        1
        for sc in scores
        if sc is not None and min(sc["human_nc"], sc["human_dac"], sc["human_ttc"]) < 1.0
    )
    return {
        "candidates": n,
        "path": str(path),
        "kept": kept,
        "human_failed": human_failed,
        "ms_per_candidate": {impl: 1000 * s / n for impl, s in seconds.items()},
        "speedup": seconds["reference"] / seconds["fast"],
        "differ": differ,
        "machine": machine(),
    }


def format_curation(report: dict[str, Any]) -> str:
    ms = report["ms_per_candidate"]
    lines = [
        f"curation hook on {report['candidates']} candidates of {report['path']}: "
        f"{report['kept']} kept ({report['kept'] / report['candidates']:.0%}); the human fails NC, "
        f"DAC or TTC on {report['human_failed']} "
        f"({report['human_failed'] / report['candidates']:.0%}; the only drops known before "
        "PDM-Closed runs)",
        f"  ms per candidate: ours {ms['fast']:.1f}, reference {ms['reference']:.1f} "
        f"({report['speedup']:.1f}x)",
    ]
    if report["differ"]:
        lines.append(f"DIFFER on {len(report['differ'])} candidate(s), e.g. {report['differ'][0]}")
    else:
        lines.append("agree: the same scenes kept, with the same fields")
    return "\n".join(lines)


def format_metric_cache(report: dict[str, Any]) -> str:
    """The report as a few lines: per version ms/scene and scenes/s of ours, the reference and
    NAVSIM's figure, the ratios, agreement and the machine."""
    m = report["machine"]
    load = m.get("load_average")
    lines = [
        f"metric cache on {report['scenes']} scenes of {report['path']} "
        f"(PDM-Closed alone: ours {report['pdm_closed_ms']['fast']:.1f} ms, reference "
        f"{report['pdm_closed_ms']['reference']:.1f} ms per scene; one run gives both references)",
        "version  ours ms/scene (scenes/s)  reference ms/scene (scenes/s)  NAVSIM ms/scene"
        "  ours vs reference  ours vs NAVSIM",
    ]
    for v, r in report["versions"].items():
        lines.append(
            f"  {v}     {r['ours_ms']:8.1f} ({r['ours_scenes_per_s']:6.1f})"
            f"        {r['reference_ms']:8.1f} ({r['reference_scenes_per_s']:6.2f})"
            f"          {r['navsim_ms']:7.0f}        {r['speedup_vs_reference']:6.1f}x"
            f"         {r['speedup_vs_navsim']:6.1f}x"
        )
    if report["disagree"]:
        first = next(iter(report["disagree"].items()))
        lines.append(
            f"DISAGREE on {len(report['disagree'])} scene(s), e.g. {first[0]}: {', '.join(first[1])}"
        )
    else:
        lines.append(
            "agree: PDM-Closed trajectories (v1, v2), centerline and route identical on every scene"
        )
    lines.append(
        f"machine: {m.get('cpu_model') or m.get('processor')}, {m.get('usable_cpus')} usable "
        f"cpus, load average {tuple(round(x, 2) for x in load) if load else 'n/a'}; NAVSIM's "
        "figures: issue 15, 2-core AMD EPYC"
    )
    return "\n".join(lines)


def metric_cache_command(
    scenes: str,
    limit: int | None,
    versions: tuple[str, ...],
    curation: bool = False,
    json_out: str | None = None,
) -> int:
    """``drift-bench metric-cache``: run, print, optionally write the JSON; exit 1 when the two
    paths disagree."""
    from drift.data.outdir import check_output

    if limit is not None and limit < 1:
        raise DriftError("--limit must be at least 1")
    if json_out:
        check_output(json_out, "file", "--json")
    report = run_metric_cache_bench(scenes, limit, versions)
    print(format_metric_cache(report))
    if curation:
        from omegaconf import OmegaConf

        from drift.config import load_config

        config = OmegaConf.to_container(load_config().data.curation, resolve=True)
        report["curation"] = run_curation_bench(scenes, config, limit)
        print(format_curation(report["curation"]))
    if json_out:
        from drift.data.atomic import atomic_write_json

        atomic_write_json(json_out, report)
        print(f"wrote {json_out}")
    return 1 if report["disagree"] or report.get("curation", {}).get("differ") else 0


__all__ = [
    "NAVSIM_MS_PER_SCENE",
    "format_curation",
    "format_metric_cache",
    "metric_cache_command",
    "run_curation_bench",
    "run_metric_cache_bench",
]
