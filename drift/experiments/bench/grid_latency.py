"""Latency of a trained model: the proposal + aggregation module alone and the full forward.

Protocol ``simple-timer-v1`` (ecosystem.md §4, the subset that needs no extra machinery): batch 1
(one scene of the split, its K proposals inside), ``model.eval()`` + ``torch.inference_mode()``,
inputs prepared beforehand, 10 warm-up calls excluded, then 100 timed calls with
``time.perf_counter`` (CUDA synchronized before each clock read), median / p90 / IQR in ms,
intra-op threads pinned (1 on CPU unless told). The full protocol (``drift-latency-v2``:
torch.utils.benchmark.Timer, precision and compile columns, K sweep, GPU script) is
``drift-bench latency`` (drift/experiments/latency_bench.py, bench/gpu.sh); these grid cells keep
the simple timer so that a grid needs no compile.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

PROTOCOL = "simple-timer-v1"
WARMUP = 10  # ecosystem.md §4: at least 10 warm-up calls, excluded
ITERATIONS = 100  # ecosystem.md §4: ≥ 100 timed calls


def time_calls(fn: Callable[[], Any], iterations: int = ITERATIONS, warmup: int = WARMUP) -> dict:
    """Median, p90 and IQR (ms) of ``fn()`` over ``iterations`` calls after ``warmup``."""
    cuda = torch.cuda.is_available()
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(iterations):
        if cuda:
            torch.cuda.synchronize()
        start = time.perf_counter()
        fn()
        if cuda:
            torch.cuda.synchronize()
        times.append((time.perf_counter() - start) * 1000.0)
    values = np.asarray(times)
    q25, q50, q75, q90 = np.percentile(values, [25, 50, 75, 90])
    return {"median_ms": float(q50), "p90_ms": float(q90), "iqr_ms": float(q75 - q25),
            "calls": iterations, "warmup": warmup}  # fmt: skip


def model_latency(
    run_dir: str | Path,
    scenes_dir: str | Path,
    overrides: list[str] | None = None,
    threads: int = 1,
    iterations: int = ITERATIONS,
) -> dict[str, Any]:
    """Time a trained run's planner on the first scene of ``scenes_dir`` (batch 1)."""
    from drift.experiments.predict import load_trained_planner
    from drift.model.planner import inference_alpha
    from drift.train.data import SceneDataset, collate
    from drift.train.rundir import device_name

    previous_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        # the run's weights, loaded strictly with its anchors (drift-predict's loader): a
        # latency row times the trained model, never a partly random one
        cfg, model, pca = load_trained_planner(run_dir, overrides)
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
        model.to(device)
        dataset = SceneDataset(scenes_dir, pca, progress=False)
        batch = {k: v.to(device) for k, v in collate([dataset[0]]).items()}
        inf = cfg.model.inference
        alpha = inference_alpha(1, list(inf.alphas), list(inf.counts)).to(device)
        out: dict[str, Any] = {
            "protocol": PROTOCOL,
            "device": device_name(),
            "threads": threads,
            "batch_size": 1,
            "proposals": int(alpha.shape[1]),
            "generator": str(cfg.model.generator.name),
            "aggregator": str(cfg.model.aggregator.name),
            "parameters": int(sum(p.numel() for p in model.parameters())),
        }
        with torch.inference_mode():
            out["full"] = time_calls(lambda: model(batch, alpha), iterations)
            scene = model.scene_tokens(batch["frames"])
            nav, ego = model.conditions(batch["command"], batch["ego"])

            def module() -> torch.Tensor:
                result = model.generator(scene, nav, ego, alpha)
                return model.aggregator(
                    result["h"], result.get("alpha", alpha), scene, nav, ego, result["p"]
                )

            out["module"] = time_calls(module, iterations)
        return out
    finally:
        torch.set_num_threads(previous_threads)
