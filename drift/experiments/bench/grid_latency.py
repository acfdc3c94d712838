"""Latency of a trained model in a grid cell: the proposal + aggregation module alone and the
full forward, timed by the one latency protocol (drift/experiments/bench/protocol.py,
``drift-latency-v2``: batch 1, ``model.eval()`` + ``torch.inference_mode()``, inputs prepared
beforehand, ≥ 10 warm-up calls excluded, ≥ 100 ``torch.utils.benchmark.Timer`` samples, median /
p90 / IQR in ms, intra-op threads pinned). The grid cell keeps eager fp32 only, so a grid needs no
compile; precision and compile columns and the K sweep are ``drift-bench latency``'s.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from drift.experiments.bench.protocol import CALLS, PROTOCOL, WARMUP, measure

ITERATIONS = CALLS  # the protocol's sample count (a test passes fewer)


def time_calls(fn: Callable[[], Any], iterations: int = ITERATIONS, warmup: int = WARMUP) -> dict:
    """Median, p90 and IQR (ms) of ``fn()`` by the protocol's clock (protocol.measure)."""
    return measure(fn, torch.get_num_threads(), iterations, warmup)[0]


def model_latency(
    run_dir: str | Path,
    scenes_dir: str | Path,
    overrides: list[str] | None = None,
    threads: int = 1,
    iterations: int = ITERATIONS,
) -> dict[str, Any]:
    """Time a trained run's planner on the first scene of ``scenes_dir`` (batch 1)."""
    from drift.model.checkpoint import load_planner
    from drift.train.data import SceneDataset, collate
    from drift.train.rundir import device_name

    previous_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        # the run's weights, loaded strictly with its anchors (drift-predict's loader): a
        # latency row times the trained model, never a partly random one
        cfg, model, pca = load_planner(run_dir, list(overrides or ()))
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
        model.to(device)
        dataset = SceneDataset(scenes_dir, pca, progress=False, inputs=model.inputs(cfg.model))
        batch = {k: v.to(device) for k, v in collate([dataset[0]]).items()}
        alpha = model.proposal_alpha(1)  # the planner's own (1, K) α row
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
            scene = model.scene_tokens(batch[model.encoder.reads])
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
