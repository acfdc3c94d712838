"""The one latency protocol (``drift-latency-v2``, ecosystem.md §4; the rules are in
drift/experiments/bench/latency.py's docstring, stored with every result): the clock, warm-up,
sample counts, precision and compile wrappers, output distances, and the hardware a number was
taken on. ``drift-bench latency`` and the grids' latency cells (grid_latency.py) both time with
:func:`measure`."""

from __future__ import annotations

import math
import os
import platform
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from drift.train.rundir import cpu_model

PROTOCOL = "drift-latency-v2"
WARMUP = 10  # ecosystem.md §4: at least 10 warm-up calls, excluded
CALLS = 100  # ecosystem.md §4: ≥ 100 timed calls
QUICK_WARMUP = 2
QUICK_CALLS = 10
COMPILE_MODES = ("eager", "default", "reduce-overhead")
PRECISIONS = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}
PARTS = ("module", "full")
RECOMPILE_LIMIT = 256  # one compiled entry per (generator, mode, precision): above dynamo's 8


# ---- the machine ------------------------------------------------------------------------------
def _nvidia_smi() -> dict[str, str]:
    fields = ("driver_version", "clocks.sm", "clocks.max.sm", "clocks.mem", "power.limit")
    try:
        out = subprocess.run(
            ["nvidia-smi", f"--query-gpu={','.join(fields)}", "--format=csv,noheader,nounits"],
            capture_output=True, text=True, timeout=10,
        )  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return {}
    if out.returncode != 0 or not out.stdout.strip():
        return {}
    values = [v.strip() for v in out.stdout.strip().splitlines()[0].split(",")]
    return dict(zip(fields, values, strict=False))


def hardware(device: torch.device, threads: int) -> dict[str, Any]:
    """Device name, versions and thread counts: what the numbers need to be compared."""
    from drift.train.rundir import git_sha

    info: dict[str, Any] = {
        "device_type": device.type,
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "threads": threads,
        "interop_threads": torch.get_num_interop_threads(),
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "cudnn": torch.backends.cudnn.version() if torch.backends.cudnn.is_available() else None,
        "python": platform.python_version(),
        "git_sha": git_sha(),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        info["device"] = torch.cuda.get_device_name(device)
        info["gpu"] = {
            "name": props.name,
            "memory_gib": round(props.total_memory / 2**30, 1),
            "multiprocessors": props.multi_processor_count,
            "capability": f"{props.major}.{props.minor}",
            **_nvidia_smi(),
        }
    else:
        info["device"] = info["cpu_model"]
    return info


def hardware_line(report: dict[str, Any]) -> str:
    hw = report["hardware"]
    sha = str(hw["git_sha"])
    sha = sha[:10] + ("-dirty" if sha.endswith("-dirty") else "")
    gpu = hw.get("gpu") or {}
    extra = f", driver {gpu['driver_version']}" if gpu.get("driver_version") else ""
    return (f"{hw['device']} ({hw['device_type']}{extra}); CPU {hw['cpu_model']}, "
            f"{hw['threads']} intra-op thread(s) of {hw['cpu_count']} CPUs; torch {hw['torch']}"
            f", CUDA {hw['cuda'] or '–'}; git {sha}")  # fmt: skip


def with_precision(fn: Callable, device: torch.device, precision: str) -> Callable:
    dtype = PRECISIONS[precision]
    if dtype is None:
        return fn

    def autocast(*args):  # noqa: ANN002, ANN202
        with torch.autocast(device.type, dtype=dtype):
            return fn(*args)

    return autocast


def compiled(fn: Callable, mode: str) -> Callable:
    return torch.compile(fn, mode=None if mode == "default" else mode)


def one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text[:300]}" if text else type(exc).__name__


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def max_distance(a: torch.Tensor | None, b: torch.Tensor | None) -> float | None:
    """Largest xy distance (m) between matching waypoints; None without outputs or if not finite."""
    if a is None or b is None:
        return None
    d = (a[..., :2].float() - b[..., :2].float()).norm(dim=-1).max()
    value = float(d)
    return value if math.isfinite(value) else None


def clone_outputs(out: tuple) -> tuple:
    return tuple(None if t is None else t.detach().float().clone() for t in out)


# ---- timing -----------------------------------------------------------------------------------
def measure(fn: Callable[[], Any], threads: int, calls: int, warmup: int,
            label: str = "", sub_label: str = "", description: str = "") -> tuple[dict, Any]:  # fmt: skip
    """(stats, torch Measurement) of ``fn()``: ``warmup`` calls, then ``calls`` per-call samples
    with ``torch.utils.benchmark.Timer`` (synchronized on CUDA; intra-op threads pinned)."""
    from torch.utils import benchmark

    for _ in range(warmup):
        fn()
    timer = benchmark.Timer(stmt="fn()", globals={"fn": fn}, num_threads=threads,
                            label=label, sub_label=sub_label, description=description)  # fmt: skip
    samples = [timer.timeit(number=1) for _ in range(calls)]
    measurement = benchmark.Measurement.merge(samples)[0]
    times = np.asarray(measurement.times, dtype=np.float64) * 1000.0
    q25, q50, q75, q90 = np.percentile(times, [25, 50, 75, 90])
    stats = {"median_ms": float(q50), "p90_ms": float(q90), "iqr_ms": float(q75 - q25),
             "mean_ms": float(times.mean()), "min_ms": float(times.min()),
             "max_ms": float(times.max()), "calls": int(len(times)), "warmup": int(warmup)}  # fmt: skip
    return stats, measurement


class Budget:
    def __init__(self, seconds: float | None) -> None:
        self.seconds = seconds
        self.start = time.perf_counter()

    def spent(self) -> bool:
        return self.seconds is not None and time.perf_counter() - self.start > self.seconds


def inductor_cache() -> dict[str, Any]:
    """Where torch.compile keeps compiled code, and whether it held any at the start: a warm
    cache makes the compile (first-call) times much shorter than a cold compile."""
    try:
        from torch._inductor.runtime.cache_dir_utils import cache_dir

        path = Path(cache_dir())
    except Exception:  # noqa: BLE001 (private API; older torch)
        path = Path(os.environ.get("TORCHINDUCTOR_CACHE_DIR", ""))
    warm = path.is_dir() and any(path.iterdir()) if str(path) else None
    return {"dir": str(path), "warm_at_start": warm}


def raise_recompile_limit() -> dict[str, int]:
    config = torch._dynamo.config
    previous = {}
    for name in ("recompile_limit", "cache_size_limit", "accumulated_recompile_limit",
                 "accumulated_cache_size_limit"):  # fmt: skip
        if hasattr(config, name):
            previous[name] = getattr(config, name)
            setattr(config, name, max(RECOMPILE_LIMIT, getattr(config, name)))
    return previous
