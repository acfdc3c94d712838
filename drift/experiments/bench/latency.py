"""``drift-bench latency``: the planner's inference latency under protocol ``drift-latency-v2``.

Protocol (ecosystem.md §4; the version string is stored with the numbers):

- batch size 1 (one scene, its K proposals inside), ``model.eval()`` + ``torch.inference_mode()``,
  fixed input shapes, weights and inputs on the device before the clock starts;
- what is timed: ``module`` = condition tokens + proposal generator + Aggregation Head (α pooling
  included) from precomputed scene tokens (what the paper's 10.82 ms covers), and ``full`` =
  encoder + module from preprocessed frames (the paper's 66.43 ms); each for generator ``drift``,
  the ``diffusion`` baseline and the ``none`` regression, in the same process on the same device;
- warm-up excluded: compiled callables first run once or twice (the compile; its time is
  reported separately, never averaged in), then every callable gets ≥ 10 warm-up calls;
- the clock: ``torch.utils.benchmark.Timer`` (it synchronizes CUDA before reading the clock and
  pins the intra-op threads), one sample per call (``Timer.timeit(number=1)``, whose own two
  warm-up calls precede each sample and are not timed), ≥ 100 samples; median, p90 and IQR of the
  raw per-call times;
- columns: eager and ``torch.compile`` (``default``; on CUDA also ``reduce-overhead`` = CUDA
  graphs), fp32 and bf16 autocast (fp16 on request), each with the largest distance (m) of the
  final plan's waypoints and of the proposals to the fp32 eager output on the same noise, so a
  fast mode that changes the plan is visible; a compile that fails is recorded with its reason;
- K sweep: the module (eager, fp32) at each proposal count K, the configured α mix with its
  counts scaled to K (largest remainder; a group rounded to 0 is dropped);
- the noise is drawn once before timing and passed in (one ``randn`` per call, not timed);
- weights: random (seeded) unless ``--run`` gives trained runs: latency does not depend on them.

``--quick`` (tests, CI) uses 2 warm-up calls and 10 samples and says so in the JSON; its numbers
are not protocol numbers. CPU timings use 1 intra-op thread unless told (ecosystem.md §4: more
threads were unstable by orders of magnitude on the 2-core machines); one setting per process.
"""

from __future__ import annotations

import datetime
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig

from drift.experiments.bench.protocol import (
    CALLS,
    PROTOCOL,
    QUICK_CALLS,
    QUICK_WARMUP,
    WARMUP,
    Budget,
    hardware,
    hardware_line,
    inductor_cache,
    raise_recompile_limit,
    sync,
)
from drift.experiments.bench.runner import LatencyRun
from drift.experiments.bench.spec import LatencySpec, check_device
from drift.experiments.bench.subjects import Subject, build_random, load_run, random_init_config
from drift.experiments.bench.summary import ratios


# ---- the benchmark ----------------------------------------------------------------------------
def run_latency(spec: LatencySpec, out: str | Path | None = None,
                log: Callable[[str], None] = print) -> dict[str, Any]:  # fmt: skip
    """Run the benchmark of ``spec``; the report (also written to ``out`` after every
    measurement, atomically, with ``complete`` false until the end)."""
    spec.check()
    device = check_device(spec.device)
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(spec.threads)
    compiling = any(m != "eager" for m in spec.compile_modes)
    previous_limits = raise_recompile_limit() if compiling else {}  # (importing dynamo: ~2 s)
    try:
        return _run(spec, device, out, log)
    finally:
        torch.set_num_threads(previous_threads)
        for name, value in previous_limits.items():
            setattr(torch._dynamo.config, name, value)


def _base_config(spec: LatencySpec) -> DictConfig:
    from drift.config import load_config

    return random_init_config(load_config(spec.profile, list(spec.overrides)))


def _run(spec: LatencySpec, device: torch.device, out: str | Path | None,
         log: Callable[[str], None]) -> dict[str, Any]:  # fmt: skip

    budget = Budget(spec.budget_s)
    calls, warmup = (QUICK_CALLS, QUICK_WARMUP) if spec.quick else (CALLS, WARMUP)
    started = time.perf_counter()
    # the models are built outside inference mode (normal parameters), everything after in it
    if spec.runs:
        subjects = [load_run(r, spec.overrides, device, spec.seed) for r in spec.runs]
        names = [s.name for s in subjects]
        for s in subjects:
            if names.count(s.name) > 1:
                s.name = f"{s.name}@{Path(s.weights).name}"
        base_cfg = subjects[0].cfg
    else:
        base_cfg = _base_config(spec)
        subjects = build_random(base_cfg, spec.generators, device, spec.seed)
    cache = inductor_cache() if any(m != "eager" for m in spec.compile_modes) else None
    with torch.inference_mode():
        report = _measure(spec, device, out, log, base_cfg, subjects, budget, calls, warmup,
                          started, cache)  # fmt: skip
    return report


def _measure(spec: LatencySpec, device: torch.device, out: str | Path | None,
             log: Callable[[str], None], base_cfg: DictConfig, subjects: list[Subject],
             budget: Budget, calls: int, warmup: int, started: float,
             cache: dict[str, Any] | None) -> dict[str, Any]:  # fmt: skip
    bench = LatencyRun(spec, device, out, log, subjects, budget, calls, warmup)
    sync(device)
    build_s = time.perf_counter() - started
    bench.report = _report_header(spec, device, base_cfg, subjects, bench.batch, bench.scene,
                                  calls, warmup, build_s, cache)  # fmt: skip
    report = bench.report
    bench.save()
    log(f"drift-bench latency ({PROTOCOL}{', quick' if spec.quick else ''}): profile "
        f"{report['profile']}, {hardware_line(report)}")  # fmt: skip
    bench.references_and_check()
    if spec.flops:
        bench.count_flops()
    bench.eager_columns()
    bench.k_sweep()
    bench.compile_columns()
    report["ratios"] = ratios(report)
    report["complete"] = True
    report["total_s"] = round(time.perf_counter() - started, 1)
    hw = report["hardware"]
    hw["load_average_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    bench.save()
    return report


def _report_header(spec: LatencySpec, device: torch.device, base_cfg: DictConfig,
                   subjects: list[Subject], batch: dict[str, torch.Tensor], scene: torch.Tensor,
                   calls: int, warmup: int, build_s: float,
                   cache: dict[str, Any] | None) -> dict[str, Any]:  # fmt: skip
    """The report before any row: protocol, hardware, inputs, the planners timed."""
    from drift.experiments.runs import config_hash

    return {
        "protocol": PROTOCOL,
        "protocol_notes": (__doc__ or "").split("\n\n", 1)[-1].strip(),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "complete": False,
        "quick": bool(spec.quick),
        "quick_note": (
            "--quick: fewer warm-up calls and samples than the protocol; for tests, "
            "not for reporting"
        )
        if spec.quick
        else None,
        "hardware": hardware(device, spec.threads),
        "profile": str(base_cfg.profile),
        "overrides": list(spec.overrides),
        "seed": int(spec.seed),
        "config_hash": config_hash(base_cfg),
        "batch_size": 1,
        "timer": "torch.utils.benchmark.Timer, one Timer.timeit(number=1) sample per call",
        "calls": calls,
        "warmup": warmup,
        "weights": (
            "random-init (seeded): latency does not depend on the weights"
            if not spec.runs
            else "trained runs: " + ", ".join(spec.runs)
        ),
        "inputs": {
            "frames": list(batch["frames"].shape),
            "scene_tokens": list(scene.shape),
            "command": list(batch["command"].shape),
            "ego": list(batch["ego"].shape),
        },
        "compile_modes": list(spec.compile_modes),
        "inductor_cache": cache,
        "precisions": list(spec.precisions),
        "k_sweep_values": list(spec.ks),
        "build_s": round(build_s, 2),
        "generators": {
            s.name: {
                "generator": s.generator,
                "weights": s.weights,
                "proposals": s.k,
                "alphas": list(s.cfg.model.inference.alphas),
                "counts": list(s.cfg.model.inference.counts),
                "aggregator": str(s.cfg.model.aggregator.name),
                "encoder": str(s.cfg.model.encoder.name),
                "config_hash": config_hash(s.cfg),
                "parameters": s.parameters(),
            }
            for s in subjects
        },
        "results": [],
        "k_sweep": [],
        "compile": [],
        "ratios": [],
    }
