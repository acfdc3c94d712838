"""``drift-bench train-throughput``: optimizer steps per second of a training stage.

Protocol ``drift-train-throughput-v1``: the profile's planner (random-init, seeded; throughput
does not depend on the weights) in a PlannerModule of the stage (stage 2 by default: everything
trainable, 1·traj + 0.1·drift + 0.2·road), on one synthetic batch of the profile's batch size and
shapes built once and moved to the device beforehand (data loading is not timed). One step is
what Lightning runs per batch: ``training_step`` (the module's own loss code, logging calls
included, without a Trainer), backward, gradient clipping at ``train.grad_clip``, AdamW step,
scheduler step, ``zero_grad``; optionally under bf16 autocast. After ``warmup`` steps (excluded),
each of ``steps`` steps is timed with ``time.perf_counter`` after a CUDA synchronize, and with
``time.process_time`` (this process's CPU seconds: on a shared CPU machine the figure other jobs
do not inflate). Out of memory at a batch size halves it (down to 1) and says so.

``flops=True`` (``--flops``) then counts the FLOPs of one more, untimed step of the same stage and
batch (drift/experiments/bench/flops.py: FlopCounterMode; forward, backward, by part of the
forward) and of the scene tokens' forward and backward alone (the encoder's share at this stage:
stage 1 freezes the backbone by default, ``train.stage1_encoder``, so only its projection gets a
backward), the machine-independent figure a GPU-hour estimate starts from.
"""

from __future__ import annotations

import contextlib
import datetime
import os
import time
import warnings
from typing import Any

import numpy as np
import torch

from drift.errors import DriftError

PROTOCOL = "drift-train-throughput-v1"
PRIOR_SIZE = 32  # drift/train/data.py: 32 prior trajectories per scene (paper §IV-A)
ROAD_SEGMENTS = 256  # boundary segments per scene: of the order the real caches hold
FLOPS_NOTE = (
    "torch.utils.flop_counter.FlopCounterMode: matrix products, convolutions and attention, "
    "forward and backward, 2 FLOPs per multiply-add; elementwise ops (norms, activations, "
    "losses) and the AdamW update (~15 FLOPs per trainable parameter) are not counted"
)


def synthetic_train_batch(cfg: Any, pca: Any, batch_size: int, seed: int) -> dict:
    """A batch with every key the stage's losses read (drift/train/data.py), seeded: frames,
    command, ego, expert poses and latent, prior latents + mask, a road corridor ±5 m."""
    from drift.experiments.bench.subjects import bev_raster, frame_size

    g = torch.Generator().manual_seed(seed)
    height, width = frame_size(cfg)
    b = int(batch_size)
    speed = torch.rand(b, 1, generator=g) * 15.0
    t = torch.arange(1, 9, dtype=torch.float32) * 0.5
    yaw = torch.randn(b, 1, generator=g) * 0.1 * t
    x = torch.cumsum(speed * 0.5 * torch.cos(yaw), dim=1)
    y = torch.cumsum(speed * 0.5 * torch.sin(yaw), dim=1)
    expert = torch.stack([x, y, yaw], dim=-1)  # (B, 8, 3)
    latent = torch.as_tensor(pca.encode(expert[..., :2].numpy()), dtype=torch.float32)
    prior = latent[:, None] + torch.randn(b, PRIOR_SIZE, latent.shape[-1], generator=g) * 0.5
    # a straight road ±5 m from x = -10 to 70 m, closed by two clip-box edges (kind 2)
    half = ROAD_SEGMENTS // 2 - 1
    xs = torch.linspace(-10.0, 70.0, half + 1)
    left = torch.stack([xs[:-1], torch.full((half,), 5.0), xs[1:], torch.full((half,), 5.0)], -1)
    right = left.clone()
    right[:, [1, 3]] = -5.0
    ends = torch.tensor([[-10.0, -5.0, -10.0, 5.0], [70.0, -5.0, 70.0, 5.0]])
    segments = torch.cat([left, right, ends])[None].expand(b, -1, -1).contiguous()
    kind = torch.cat(
        [torch.ones(2 * half, dtype=torch.int8), torch.full((2,), 2, dtype=torch.int8)]
    )
    command = torch.zeros(b, 4)
    command[:, 1] = 1.0
    batch = {
        "frames": torch.rand(b, 4, 3, height, width, generator=g),
        "command": command,
        "ego": torch.cat([speed, torch.zeros(b, 1), torch.randn(b, 2, generator=g) * 0.5], -1),
        "expert": expert,
        "expert_latent": latent,
        "prior_latent": prior,
        "prior_mask": torch.ones(b, PRIOR_SIZE, dtype=torch.bool),
        "road_segments": segments,
        "road_kind": kind[None].expand(b, -1).contiguous(),
        "index": torch.arange(b),
    }
    return bev_raster(cfg, batch, b, g)  # the BEV raster of a bev encoder, drawn last


def _autocast(device: torch.device, precision: str) -> Any:
    """The step's autocast context: bf16 autocast, or none."""
    if precision == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def _forward(module: Any, batch: dict, index: int, device: torch.device,
             precision: str) -> torch.Tensor:  # fmt: skip
    """The loss of one step: ``training_step`` (Lightning's per-batch call) under its autocast."""
    with _autocast(device, precision):
        return module.training_step(batch, index)


def _update(loss: torch.Tensor, params: list, optimizer: Any, scheduler: Any,
            clip: float) -> None:  # fmt: skip
    """The rest of one step: backward, gradient clipping, AdamW and scheduler step, zero_grad."""
    loss.backward()
    if clip > 0:
        torch.nn.utils.clip_grad_norm_(params, clip)
    optimizer.step()
    scheduler.step()
    optimizer.zero_grad(set_to_none=True)


def _optimizer(module: Any) -> tuple[list, Any, Any]:
    """(trainable parameters, AdamW, its scheduler) as the module configures them."""
    params = [p for p in module.model.parameters() if p.requires_grad]
    optimizers = module.configure_optimizers()
    return params, optimizers["optimizer"], optimizers["lr_scheduler"]["scheduler"]


def _steps(module: Any, batch: dict, steps: int, warmup: int, device: torch.device,
           precision: str, clip: float) -> tuple[list[float], list[float]]:  # fmt: skip
    params, optimizer, scheduler = _optimizer(module)
    times, cpu_times = [], []
    for index in range(warmup + steps):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start, cpu_start = time.perf_counter(), time.process_time()
        loss = _forward(module, batch, index, device, precision)
        _update(loss, params, optimizer, scheduler, clip)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        if index >= warmup:
            times.append(time.perf_counter() - start)
            cpu_times.append(time.process_time() - cpu_start)
    return times, cpu_times


def _flops(module: Any, batch: dict, index: int, device: torch.device, precision: str,
           clip: float, size: int) -> dict[str, Any]:  # fmt: skip
    """FLOPs of one more step (untimed, after the timed ones; drift/experiments/bench/flops.py)
    and of the scene tokens' forward and backward alone (the encoder's share)."""
    from drift.experiments.bench.flops import encoder_step_flops, step_flops

    params, optimizer, scheduler = _optimizer(module)
    counted = step_flops(
        lambda: _forward(module, batch, index, device, precision),
        lambda loss: _update(loss, params, optimizer, scheduler, clip),
        module.model,
    )  # fmt: skip
    reads = getattr(module.model.encoder, "reads", "frames")
    encoder = encoder_step_flops(module.model, batch[reads], lambda: _autocast(device, precision))
    counted.update({
        "batch_size": size,
        "per_scene": counted["per_step"] / size,
        "encoder_step": encoder,  # encoder + projection, forward and backward, at this stage
        "counter": FLOPS_NOTE,
    })  # fmt: skip
    return counted


def train_throughput(profile: str = "smoke", device: str = "cpu", steps: int = 30,
                     warmup: int = 5, batch_size: int | None = None, stage: int = 2,
                     precision: str = "fp32", threads: int = 1, seed: int = 0,
                     overrides: list[str] | None = None, out: str | None = None,
                     flops: bool = False) -> dict[str, Any]:  # fmt: skip
    """Steps per second of ``stage`` at the profile's batch size (the report, a dict; also
    written to ``out`` after every attempt, ``complete`` false until the end); with ``flops``
    also the FLOPs of one step (``flops_per_step``, ``flops_per_scene``, details in ``flops``)."""
    from drift.config import load_config
    from drift.data.atomic import atomic_write_json
    from drift.experiments.bench.protocol import hardware
    from drift.experiments.bench.spec import check_device
    from drift.experiments.bench.subjects import random_init_config, synthetic_pca
    from drift.experiments.runs import config_hash

    torch_device = check_device(device)
    if steps < 1 or warmup < 0:
        raise DriftError(f"--steps {steps} / --warmup {warmup}: need steps ≥ 1 and warmup ≥ 0")
    if stage not in (1, 2):
        raise DriftError(f"--stage {stage}: 1 or 2")
    if precision not in ("fp32", "bf16"):
        raise DriftError(f"--precision {precision!r}: fp32 or bf16")
    if threads < 1:
        raise DriftError(f"--threads {threads}: need at least 1")
    from drift.train.module import PlannerModule  # Lightning: imported once the input is good

    cfg = random_init_config(load_config(profile, list(overrides or [])))
    size = int(batch_size or cfg.train.batch_size)
    if size < 1:
        raise DriftError(f"--batch-size {size}: need at least 1")
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    report: dict[str, Any] = {
        "protocol": PROTOCOL,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "hardware": hardware(torch_device, threads),
        "profile": str(cfg.profile),
        "overrides": list(overrides or []),
        "config_hash": config_hash(cfg),
        "seed": seed,
        "stage": stage,
        "precision": precision,
        "requested_batch_size": size,
        "warmup_steps": warmup,
        "steps": steps,
        "weights": "random-init (seeded): throughput does not depend on the weights",
        "attempts": [],
        "complete": False,
    }

    def save() -> None:
        if out is not None:
            atomic_write_json(out, report)

    try:
        save()
        pca = synthetic_pca(seed, int(cfg.model.latent_dim))
        while True:
            torch.manual_seed(seed)
            module = PlannerModule(cfg, pca, stage).to(torch_device)
            module.train()
            module.total_steps = warmup + steps
            batch = {k: v.to(torch_device) for k, v in
                     synthetic_train_batch(cfg, pca, size, seed).items()}  # fmt: skip
            if torch_device.type == "cuda":
                torch.cuda.reset_peak_memory_stats(torch_device)
            try:
                with warnings.catch_warnings():  # no Trainer: self.log is a no-op that warns
                    warnings.filterwarnings("ignore", message=".*self.log.*")
                    times, cpu_times = _steps(module, batch, steps, warmup, torch_device,
                                              precision, float(cfg.train.grad_clip))  # fmt: skip
            except torch.cuda.OutOfMemoryError as exc:
                report["attempts"].append({"batch_size": size, "error": str(exc).split("\n")[0]})
                save()
                del module, batch
                torch.cuda.empty_cache()
                if size == 1:
                    raise DriftError("out of memory at batch size 1") from None
                size = max(1, size // 2)
                continue
            break
        values = np.asarray(times)
        median = float(np.median(values))
        report.update({
            "batch_size": size,
            "parameters": int(sum(p.numel() for p in module.model.parameters())),
            "trainable": int(sum(p.numel() for p in module.model.parameters()
                                 if p.requires_grad)),
            "losses": dict(module.weights),
            "step_median_s": median,
            "step_p90_s": float(np.percentile(values, 90)),
            "step_mean_s": float(values.mean()),
            "steps_per_s": 1.0 / median,
            "samples_per_s": size / median,
            # CPU seconds of this process per step (all its threads): on a shared machine the
            # wall time counts other jobs' turns too; this does not
            "step_cpu_median_s": float(np.median(cpu_times)),
        })  # fmt: skip
        if torch_device.type == "cuda":
            report["peak_memory_gib"] = round(
                torch.cuda.max_memory_allocated(torch_device) / 2**30, 2
            )
        if flops:
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=".*self.log.*")
                counted = _flops(module, batch, warmup + steps, torch_device, precision,
                                 float(cfg.train.grad_clip), size)  # fmt: skip
            report.update({"flops_per_step": counted["per_step"],
                           "flops_per_scene": counted["per_scene"], "flops": counted})  # fmt: skip
        report["hardware"]["load_average_end"] = (
            list(os.getloadavg()) if hasattr(os, "getloadavg") else None
        )
        report["complete"] = True
        save()
        return report
    finally:
        torch.set_num_threads(previous)


def format_throughput(report: dict[str, Any]) -> str:
    from drift.experiments.bench.protocol import hardware_line

    note = ""
    if report.get("attempts"):
        note = f" (out of memory at {', '.join(str(a['batch_size']) for a in report['attempts'])})"
    return (f"{report['protocol']}: profile {report['profile']}, stage {report['stage']}, "
            f"{report['precision']}, batch {report['batch_size']}{note}: "
            f"{report['steps_per_s']:.2f} steps/s ({report['samples_per_s']:.1f} samples/s; "
            f"step median {1e3 * report['step_median_s']:.1f} ms, p90 "
            f"{1e3 * report['step_p90_s']:.1f} ms over {report['steps']} steps after "
            f"{report['warmup_steps']} warm-up; CPU {1e3 * report['step_cpu_median_s']:.1f} ms "
            f"per step){_flops_line(report)}\nhardware: {hardware_line(report)}")  # fmt: skip


def _flops_line(report: dict[str, Any]) -> str:
    """'; 1.23 TFLOP per step (…)' of a report with FLOPs, else ''."""
    from drift.experiments.bench.flops import flop_text

    counted = report.get("flops")
    if not counted:
        return ""
    encoder = counted.get("encoder_step")
    share = f", encoder {100 * encoder['per_step'] / counted['per_step']:.1f}%" if encoder else ""
    return (
        f"\nFLOPs (FlopCounterMode, one step): {flop_text(counted['per_step'])} per step, "
        f"{flop_text(counted['per_scene'])} per scene (forward "
        f"{flop_text(counted['forward'])}, backward {flop_text(counted['backward'])}{share})"
    )
