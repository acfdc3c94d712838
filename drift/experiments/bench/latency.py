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
import math
import os
import platform
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from drift.errors import DriftError
from drift.train.rundir import cpu_model

PROTOCOL = "drift-latency-v2"
WARMUP = 10  # ecosystem.md §4: at least 10 warm-up calls, excluded
CALLS = 100  # ecosystem.md §4: ≥ 100 timed calls
QUICK_WARMUP = 2
QUICK_CALLS = 10
DEFAULT_K = (1, 8, 16, 48, 96)
GENERATORS = ("drift", "diffusion", "none")
SWEEP_GENERATORS = ("drift", "diffusion")  # `none` has no proposals: K only sizes its queries
DEVICES = ("cpu", "cuda")
COMPILE_MODES = ("eager", "default", "reduce-overhead")
PRECISIONS = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}
PARTS = ("module", "full")
RECOMPILE_LIMIT = 256  # one compiled entry per (generator, mode, precision): above dynamo's 8


# ---- arguments --------------------------------------------------------------------------------
def parse_list(text: str, valid: Sequence[str], option: str) -> list[str]:
    """'a,b' → ['a', 'b'], each in ``valid``, or a one-line DriftError."""
    items = [item.strip() for item in str(text).split(",") if item.strip()]
    bad = [item for item in items if item not in valid]
    if not items or bad:
        raise DriftError(
            f"{option} {text!r}: expected a comma-separated list of {', '.join(valid)}"
        )
    return list(dict.fromkeys(items))


def parse_k(text: str) -> list[int]:
    """'1,8,48' → [1, 8, 48]: positive proposal counts, or a one-line DriftError."""
    try:
        values = [int(item) for item in str(text).split(",") if item.strip()]
    except ValueError:
        values = []
    if not values or min(values) < 1:
        raise DriftError(
            f"--k {text!r}: expected positive integers separated by commas, e.g. 1,8,48"
        )
    return sorted(set(values))


def check_device(name: str) -> torch.device:
    """'cpu' or 'cuda' (which needs a CUDA device), or a one-line DriftError."""
    if name not in DEVICES:
        raise DriftError(f"--device {name!r}: expected one of {', '.join(DEVICES)}")
    if name == "cuda" and not torch.cuda.is_available():
        raise DriftError(
            "--device cuda: no CUDA device is available to torch "
            f"{torch.__version__} (torch.cuda.is_available() is False); use --device cpu"
        )
    return torch.device(name)


@dataclass
class LatencySpec:
    """What ``drift-bench latency`` measures (its arguments, checked)."""

    profile: str = "smoke"
    device: str = "cpu"
    ks: list[int] = field(default_factory=lambda: list(DEFAULT_K))
    runs: list[str] = field(default_factory=list)
    threads: int = 1
    quick: bool = False
    compile_modes: list[str] | None = None  # None: eager + default (+ reduce-overhead on CUDA)
    precisions: list[str] = field(default_factory=lambda: ["fp32", "bf16"])
    generators: list[str] = field(default_factory=lambda: list(GENERATORS))
    seed: int = 0
    overrides: list[str] = field(default_factory=list)
    budget_s: float | None = None  # no new measurement starts after this many seconds

    def check(self) -> None:
        check_device(self.device)
        if self.threads < 1:
            raise DriftError(f"--threads {self.threads}: need at least 1")
        if self.compile_modes is None:
            self.compile_modes = ["eager", "default"]
            if self.device == "cuda":
                self.compile_modes.append("reduce-overhead")
        bad = [m for m in self.compile_modes if m not in COMPILE_MODES]
        if bad or not self.compile_modes:
            raise DriftError(f"--compile {','.join(self.compile_modes)}: valid modes are "
                             f"{', '.join(COMPILE_MODES)}")  # fmt: skip
        if "reduce-overhead" in self.compile_modes and self.device != "cuda":
            raise DriftError("--compile reduce-overhead (CUDA graphs) needs --device cuda")
        if "eager" not in self.compile_modes:
            self.compile_modes.insert(0, "eager")  # the reference column
        if "fp32" not in self.precisions:
            self.precisions.insert(0, "fp32")  # the reference precision
        bad = [p for p in self.precisions if p not in PRECISIONS]
        if bad:
            raise DriftError(f"--precision {','.join(bad)}: valid are {', '.join(PRECISIONS)}")
        if self.budget_s is not None and self.budget_s <= 0:
            raise DriftError(f"--budget-s {self.budget_s}: must be positive")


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


# ---- configs, models and inputs ---------------------------------------------------------------
def scaled_counts(alphas: Sequence[float], counts: Sequence[int], k: int) -> tuple[list, list]:
    """The α mix of ``counts`` scaled to ``k`` proposals (largest remainder; groups rounded to
    zero are dropped): [0.5, 0.9] × [32, 16] → K=1: [0.5] × [1]; K=8: [5, 3]; K=96: [64, 32]."""
    total = float(sum(counts))
    exact = [k * c / total for c in counts]
    floors = [int(math.floor(e)) for e in exact]
    order = sorted(range(len(exact)), key=lambda i: (-(exact[i] - floors[i]), i))
    for i in order[: k - sum(floors)]:
        floors[i] += 1
    kept = [(float(a), n) for a, n in zip(alphas, floors, strict=True) if n > 0]
    return [a for a, _ in kept], [n for _, n in kept]


def frame_size(cfg: DictConfig) -> tuple[int, int]:
    """(H, W) of the cache's camera frames for this config (what the encoder is fed)."""
    width = int(cfg.data.image_width)
    if cfg.data.source == "navsim":
        from drift.data.navsim.images import frame_size as navsim_frame_size

        navsim = cfg.data.navsim
        w, h = navsim_frame_size(width, int(navsim.image_height), int(navsim.crop_rows))
        return h, w
    return int(round(1080 * width / 1920.0)), width  # CAM_F0 scaled, 16:9 (synth camera)


def synthetic_pca(seed: int = 0, latent_dim: int = 8):  # noqa: ANN201 (TrajectoryPCA)
    """A PCA of seeded forward-driving trajectories: a stand-in for a run's pca.npz."""
    from drift.model.pca import TrajectoryPCA

    rng = np.random.default_rng(seed)
    n = 512
    t = np.arange(1, 9) * 0.5
    speed = rng.uniform(0.0, 15.0, (n, 1))
    yaw_rate = rng.normal(0.0, 0.15, (n, 1))
    heading = yaw_rate * t
    step = speed * 0.5
    x = np.cumsum(step * np.cos(heading), axis=1)
    y = np.cumsum(step * np.sin(heading), axis=1) + rng.normal(0.0, 0.05, (n, 8))
    return TrajectoryPCA.fit(np.stack([x, y], axis=-1), latent_dim)


def random_init_config(cfg: DictConfig) -> DictConfig:
    """The config with encoder arguments a random init can build (an encoder's
    ``random_init_args`` hook: the paper profile's V-JEPA 2 without weights → the ViT-L config)."""
    from drift.registry import ENCODERS

    name = cfg.model.encoder.name
    hook = getattr(ENCODERS.get(name), "random_init_args", None)
    if hook is not None:
        args = OmegaConf.to_container(cfg.model.encoder.args.get(name) or {}, resolve=True)
        cfg.model.encoder.args[name] = hook(args)
    return cfg


def generator_config(base: DictConfig, generator: str, k: int | None = None) -> DictConfig:
    """``base`` with ``generator`` in place of its generator (and its α counts scaled to K)."""
    cfg = base.copy()
    cfg.model.generator.name = generator
    if k is not None:
        inf = cfg.model.inference
        alphas, counts = scaled_counts(list(inf.alphas), list(inf.counts), k)
        inf.alphas, inf.counts = alphas, counts
        if generator == "diffusion":
            cfg.model.generator.args.setdefault("diffusion", {})
            cfg.model.generator.args.diffusion.anchors_count = int(k)
    return cfg


def inputs(cfg: DictConfig, device: torch.device, seed: int) -> dict[str, torch.Tensor]:
    """A synthetic batch of 1 with the model's keys (drift/train/data.py): frames (1, 4, 3, H, W)
    in [0, 1] at the profile's frame size, a "straight" command, ego (vx, vy, ax, ay)."""
    height, width = frame_size(cfg)
    generator = torch.Generator().manual_seed(seed)
    return {
        "frames": torch.rand(1, 4, 3, height, width, generator=generator).to(device),
        "command": torch.tensor([[0.0, 1.0, 0.0, 0.0]], device=device),
        "ego": torch.tensor([[8.0, 0.0, 0.5, 0.0]], device=device),
    }


def _noise(generator: torch.nn.Module, k: int, seed: int, device: torch.device):  # noqa: ANN202
    dim = getattr(generator, "noise_dim", None)
    if dim is None:
        return None
    gen = torch.Generator().manual_seed(seed + 1)
    return torch.randn(1, k, int(dim), generator=gen).to(device)


def _count(module: torch.nn.Module | None) -> int:
    return int(sum(p.numel() for p in module.parameters())) if module is not None else 0


@dataclass
class Subject:
    """One planner to time: a generator with its model, α row and fixed noise."""

    name: str  # the label: the generator's name (or name@run for two runs of one generator)
    generator: str
    cfg: DictConfig
    model: torch.nn.Module
    weights: str
    alpha: torch.Tensor = None  # (1, K)
    noise: torch.Tensor | None = None

    @property
    def k(self) -> int:
        return int(self.alpha.shape[1])

    def parameters(self) -> dict[str, int]:
        m = self.model
        encoder = _count(m.encoder) + _count(m.scene_projection)
        module = _count(m.conditions) + _count(m.generator) + _count(m.aggregator)
        return {"total": encoder + module, "encoder": encoder, "module": module,
                "generator": _count(m.generator), "aggregator": _count(m.aggregator)}  # fmt: skip


def _alpha_row(cfg: DictConfig, device: torch.device) -> torch.Tensor:
    from drift.model.planner import inference_alpha

    inf = cfg.model.inference
    return inference_alpha(1, list(inf.alphas), list(inf.counts)).to(device)


def _placeholder_encoder(cfg: DictConfig) -> DictConfig:
    """cfg with a tiny CNN of the planner width in place of the encoder: the planner is built
    around it and then gets the shared encoder (one paper-size ViT built once, not per planner)."""
    cfg = cfg.copy()
    dim = int(cfg.model.dim)
    cfg.model.encoder.name = "cnn"
    cfg.model.encoder.args["cnn"] = {"dim": dim, "channels": [4], "frames": 1}
    return cfg


def build_random(base: DictConfig, generators: Sequence[str], device: torch.device,
                 seed: int) -> list[Subject]:  # fmt: skip
    """Random-init (seeded) planners for ``generators`` sharing one encoder."""
    from drift.config import validate
    from drift.model.planner import DriftPlanner
    from drift.registry import ENCODERS

    pca = synthetic_pca(seed, int(base.model.latent_dim))
    torch.manual_seed(seed)
    from drift.model.planner import create_component

    encoder = create_component(ENCODERS, base.model.encoder).to(device).eval()
    encoder_dim = getattr(encoder, "dim", int(base.model.dim))
    if encoder_dim != int(base.model.dim):
        torch.manual_seed(seed)
        projection = torch.nn.Linear(encoder_dim, int(base.model.dim)).to(device).eval()
    else:
        projection = torch.nn.Identity()
    subjects = []
    for name in generators:
        cfg = generator_config(base, name)
        validate(cfg)
        torch.manual_seed(seed)
        # DriftPlanner as drift.train.module.build_model makes it (without importing Lightning)
        model = DriftPlanner(_placeholder_encoder(cfg).model, pca.torch_decoder())
        model.encoder, model.scene_projection = encoder, projection
        model.to(device).eval()
        subject = Subject(name, name, cfg, model, "random-init")
        subject.alpha = _alpha_row(cfg, device)
        subject.noise = _noise(model.generator, subject.k, seed, device)
        subjects.append(subject)
    return subjects


def load_run(run_dir: str | Path, overrides: Sequence[str], device: torch.device,
             seed: int) -> Subject:  # fmt: skip
    """A trained run's planner (final weights), loaded as drift-predict loads it."""
    from drift.config import apply_overrides, validate
    from drift.model.pca import TrajectoryPCA
    from drift.model.planner import DriftPlanner
    from drift.train.run import ANCHORS_FILE, load_anchors
    from drift.train.rundir import load_run_config

    run_dir = Path(run_dir)
    cfg = apply_overrides(load_run_config(run_dir), list(overrides))
    validate(cfg)
    if cfg.model.planner != "drift":
        raise DriftError(f"{run_dir}: planner {cfg.model.planner!r} has no proposal module to time")
    weights = run_dir / "checkpoints" / "model.pt"
    if not weights.exists():
        raise DriftError(f"{run_dir}: no final weights {weights.name}; finish drift-train first")
    pca = TrajectoryPCA.load(run_dir / "pca.npz")
    anchors_path = run_dir / ANCHORS_FILE
    anchors = load_anchors(anchors_path) if anchors_path.exists() else None
    model = DriftPlanner(cfg.model, pca.torch_decoder(), anchors=anchors)  # as build_model
    state = torch.load(weights, weights_only=True, map_location="cpu")
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise DriftError(f"{weights}: does not fit the run's config ({first})") from None
    model.to(device).eval()
    name = str(cfg.model.generator.name)
    subject = Subject(name, name, cfg, model, str(run_dir))
    subject.alpha = _alpha_row(cfg, device)
    subject.noise = _noise(model.generator, subject.k, seed, device)
    return subject


def sweep_generator(subject: Subject, k: int, device: torch.device, seed: int):  # noqa: ANN201
    """(generator module, α row, noise, weights note) of ``subject`` at K proposals. `drift`
    takes any K with its own weights; `diffusion` has one slot per anchor, so another K is a
    random-init (seeded) generator with K anchors on the same aggregator."""
    from drift.model.planner import create_component, inference_alpha
    from drift.registry import GENERATORS

    inf = subject.cfg.model.inference
    alphas, counts = scaled_counts(list(inf.alphas), list(inf.counts), k)
    alpha = inference_alpha(1, alphas, counts).to(device)
    generator, weights = subject.model.generator, subject.weights
    anchors = getattr(generator, "anchors", None)
    if anchors is not None and anchors.shape[0] != k:
        cfg = generator_config(subject.cfg, subject.generator, k)
        torch.manual_seed(seed)
        with torch.inference_mode(False):  # normal parameters, also when called in the benchmark
            generator = create_component(
                GENERATORS, cfg.model.generator, dim=int(cfg.model.dim),
                pca=subject.model.generator.pca, latent_dim=int(cfg.model.latent_dim),
                anchors=None, slot_alphas=tuple(alpha[0].tolist()),
            ).to(device).eval()  # fmt: skip
        weights = "random-init"
    return generator, alpha, _noise(generator, k, seed, device), weights


# ---- callables --------------------------------------------------------------------------------
def module_fn(model: torch.nn.Module, generator: torch.nn.Module | None = None) -> Callable:
    """(scene tokens, command, ego, α, noise) → (plan (1, 8, 3), proposals (1, K, 8, 2) | None):
    condition tokens + generator + Aggregation Head, as DriftPlanner.forward after the encoder."""
    generator = generator if generator is not None else model.generator

    def module(scene, command, ego, alpha, noise):  # noqa: ANN001, ANN202
        nav, ego_token = model.conditions(command, ego)
        out = generator(scene, nav, ego_token, alpha, noise)
        plan = model.aggregator(out["h"], out["alpha"], scene, nav, ego_token, out["p"])
        return plan, out["p"]

    return module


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


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def max_distance(a: torch.Tensor | None, b: torch.Tensor | None) -> float | None:
    """Largest xy distance (m) between matching waypoints; None without outputs or if not finite."""
    if a is None or b is None:
        return None
    d = (a[..., :2].float() - b[..., :2].float()).norm(dim=-1).max()
    value = float(d)
    return value if math.isfinite(value) else None


def _clone(out: tuple) -> tuple:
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


def _set_recompile_limit() -> dict[str, int]:
    config = torch._dynamo.config
    previous = {}
    for name in ("recompile_limit", "cache_size_limit", "accumulated_recompile_limit",
                 "accumulated_cache_size_limit"):  # fmt: skip
        if hasattr(config, name):
            previous[name] = getattr(config, name)
            setattr(config, name, max(RECOMPILE_LIMIT, getattr(config, name)))
    return previous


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
    previous_limits = _set_recompile_limit() if compiling else {}  # (importing dynamo: ~2 s)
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
    from drift.data.atomic import atomic_write_json
    from drift.experiments.runs import config_hash

    batch = inputs(subjects[0].cfg, device, spec.seed)
    scene = subjects[0].model.scene_tokens(batch["frames"])
    _sync(device)
    build_s = time.perf_counter() - started

    report: dict[str, Any] = {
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

    def save() -> None:
        if out is not None:
            atomic_write_json(out, report)

    save()
    log(f"drift-bench latency ({PROTOCOL}{', quick' if spec.quick else ''}): profile "
        f"{report['profile']}, {hardware_line(report)}")  # fmt: skip

    # per subject: the module and full callables (eager fp32 + references on the fixed noise)
    scene_eager = {}  # id(encoder) → scene-token callable
    for s in subjects:
        scene_eager.setdefault(id(s.model.encoder), s.model.scene_tokens)
    references: dict[tuple[str, str], tuple] = {}

    def args_for(s: Subject, part: str) -> tuple:
        first = batch["frames"] if part == "full" else scene
        if part == "module" and s.model.encoder is not subjects[0].model.encoder:
            first = s.model.scene_tokens(batch["frames"])
        return (first, batch["command"], batch["ego"], s.alpha, s.noise)

    def part_fn(s: Subject, part: str, module: Callable, scene_fn: Callable) -> Callable:
        if part == "module":
            return module

        def full(frames, command, ego, alpha, noise):  # noqa: ANN001, ANN202
            return module(scene_fn(frames), command, ego, alpha, noise)

        return full

    for s in subjects:
        for part in PARTS:
            fn = part_fn(s, part, module_fn(s.model), scene_eager[id(s.model.encoder)])
            references[(s.name, part)] = _clone(fn(*args_for(s, part)))
    # a check that the composition is the planner's forward
    s0 = subjects[0]
    forward = s0.model(batch, s0.alpha, s0.noise)
    composed = references[(s0.name, "full")][0]
    report["full_matches_forward_m"] = max_distance(forward["trajectory"], composed)

    def record(row: dict[str, Any], into: str = "results") -> None:
        report[into].append(row)
        save()
        if row["status"] == "ok":
            extra = ""
            if row.get("plan_max_diff_m") is not None and (row["compile"], row["precision"]) != (
                "eager",
                "fp32",
            ):
                extra = f"  Δplan {row['plan_max_diff_m']:.2e} m"
            log(f"  {row['generator']:>10} {row['part']:>6} K={row['proposals']:<3} "
                f"{row['compile']:>15} {row['precision']:>4}: median {row['median_ms']:8.3f} ms"
                f"  p90 {row['p90_ms']:8.3f}  IQR {row['iqr_ms']:.3f}{extra}")  # fmt: skip
        else:
            log(f"  {row['generator']:>10} {row['part']:>6} {row['compile']:>15} "
                f"{row['precision']:>4}: {row['status']}: {row.get('reason')}")  # fmt: skip

    def time_row(s: Subject, part: str, mode: str, precision: str, fn: Callable, args: tuple,
                 reference: tuple | None, k: int, weights: str, first_calls: list | None = None,
                 into: str = "results") -> None:  # fmt: skip
        row: dict[str, Any] = {"generator": s.name, "part": part, "compile": mode,
                               "precision": precision, "proposals": k, "weights": weights}  # fmt: skip
        if budget.spent():
            row.update(status="skipped", reason=f"time budget of {spec.budget_s:g} s spent")
            record(row, into)
            return
        step = fn
        if mode == "reduce-overhead":

            def step(*a):  # noqa: ANN002, ANN202 (a new CUDA-graph generation per call)
                torch.compiler.cudagraph_mark_step_begin()
                return fn(*a)

        try:
            if first_calls is not None:  # the compile: first (and second) call, not averaged in
                for index in range(2):
                    t0 = time.perf_counter()
                    step(*args)
                    _sync(device)
                    row["first_call_s" if index == 0 else "second_call_s"] = round(
                        time.perf_counter() - t0, 4
                    )
            output = _clone(step(*args))
            stats, measurement = measure(
                lambda: step(*args), spec.threads, calls, warmup,
                label=f"{part} latency, batch 1", sub_label=f"{s.name} K={k}",
                description=f"{mode}/{precision}",
            )  # fmt: skip
        except Exception as exc:  # a compile or a run that fails is a result, not a crash
            row.update(status="failed", reason=one_line(exc))
            record(row, into)
            return
        row.update(status="ok", **stats)
        if reference is not None:
            row["plan_max_diff_m"] = max_distance(output[0], reference[0])
            row["proposals_max_diff_m"] = max_distance(output[1], reference[1])
            row["finite"] = bool(torch.isfinite(output[0]).all())
        record(row, into)

    # 1. eager, every precision
    for precision in spec.precisions:
        for s in subjects:
            module = with_precision(module_fn(s.model), device, precision)
            scene_fn = with_precision(scene_eager[id(s.model.encoder)], device, precision)
            for part in PARTS:
                fn = part_fn(s, part, module, scene_fn)
                time_row(s, part, "eager", precision, fn, args_for(s, part),
                         references[(s.name, part)], s.k, s.weights)  # fmt: skip

    # 2. the K sweep: module, eager, fp32
    for s in subjects:
        if s.generator not in SWEEP_GENERATORS:
            continue
        for k in spec.ks:
            generator, alpha, noise, weights = sweep_generator(s, k, device, spec.seed)
            fn = module_fn(s.model, generator)
            args = (args_for(s, "module")[0], batch["command"], batch["ego"], alpha, noise)
            time_row(s, "module", "eager", "fp32", fn, args, None, k, weights, into="k_sweep")

    # 3. torch.compile columns: the module first (the headline), then the full model. `default`
    # full = the compiled encoder (once per mode and precision, shared by the planners that share
    # it) + the compiled module; `reduce-overhead` full = one compiled graph per planner (two
    # CUDA-graph callables in sequence trip cudagraph trees' generation heuristics,
    # pytorch/pytorch#160281, #122192)
    compiled_modules: dict[tuple, Callable] = {}
    order = [("module", m) for m in ("reduce-overhead", "default")] + [
        ("full", m) for m in ("default", "reduce-overhead")
    ]
    for part, mode in order:
        if mode not in spec.compile_modes:
            continue
        for precision in spec.precisions:
            encoders: dict[int, Callable] = {}
            for s in subjects:
                key = (s.name, mode, precision)
                if part == "full" and mode == "reduce-overhead":
                    eager = part_fn(s, "full", module_fn(s.model), scene_eager[id(s.model.encoder)])
                    fn = compiled(with_precision(eager, device, precision), mode)
                    target = f"encoder+module (one graph):{s.name}"
                else:
                    if key not in compiled_modules:
                        compiled_modules[key] = compiled(
                            with_precision(module_fn(s.model), device, precision), mode
                        )
                    scene_fn = None
                    target = f"module:{s.name}"
                    if part == "full":
                        enc = id(s.model.encoder)
                        if enc not in encoders:
                            encoders[enc] = compiled(
                                with_precision(scene_eager[enc], device, precision), mode
                            )
                        scene_fn = encoders[enc]
                        target = f"encoder + module:{s.name}"
                    fn = part_fn(s, part, compiled_modules[key], scene_fn)
                before = len(report["results"])
                time_row(s, part, mode, precision, fn, args_for(s, part),
                         references[(s.name, part)], s.k, s.weights, first_calls=[])  # fmt: skip
                row = report["results"][before]
                entry = {"target": target, "mode": mode, "precision": precision}
                if row["status"] == "ok":
                    entry["first_call_s"] = row.get("first_call_s")
                    entry["second_call_s"] = row.get("second_call_s")
                else:
                    entry[row["status"]] = row.get("reason")
                report["compile"].append(entry)
    report["ratios"] = ratios(report)
    report["complete"] = True
    report["total_s"] = round(time.perf_counter() - started, 1)
    hw = report["hardware"]
    hw["load_average_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    save()
    return report


def ratios(report: dict[str, Any]) -> list[dict[str, Any]]:
    """diffusion / drift median ratios for every column both have at the same K (results and
    K sweep)."""
    out = []
    for kind in ("results", "k_sweep"):
        rows = {(r["generator"], r["part"], r["compile"], r["precision"], r["proposals"]): r
                for r in report[kind] if r["status"] == "ok"}  # fmt: skip
        for (gen, part, mode, precision, k), row in rows.items():
            if gen != "drift":
                continue
            other = None
            for (g2, p2, m2, pr2, k2), row2 in rows.items():
                if g2 == "diffusion" and (p2, m2, pr2, k2) == (part, mode, precision, k):
                    other = row2  # the same K only (trained runs may differ)
            if other is not None:
                out.append({"table": kind, "part": part, "compile": mode, "precision": precision,
                            "proposals": k, "drift_ms": row["median_ms"],
                            "diffusion_ms": other["median_ms"],
                            "diffusion_over_drift": other["median_ms"] / row["median_ms"]})  # fmt: skip
    return out


# ---- the printed table ------------------------------------------------------------------------
def _cell(row: dict[str, Any] | None) -> str:
    if row is None:
        return "–"
    if row["status"] != "ok":
        return row["status"]
    return f"{row['median_ms']:.3f} ({row['p90_ms']:.3f})"


def format_latency(report: dict[str, Any]) -> str:
    """A readable summary: median (p90) ms per generator × part × column, the K sweep, ratios."""
    columns = [(m, p) for m in report["compile_modes"] for p in report["precisions"]]
    lines = [
        f"{report['protocol']}{' (QUICK: not protocol numbers)' if report['quick'] else ''}: "
        f"profile {report['profile']}, batch 1, {report['calls']} calls after "
        f"{report['warmup']} warm-up; {report['weights']}",
        f"hardware: {hardware_line(report)}",
        "median (p90) ms",
    ]
    header = f"{'generator':>12} {'part':>6} {'K':>3} " + " ".join(
        f"{m + '/' + p:>22}" for m, p in columns
    )
    lines.append(header)
    index = {(r["generator"], r["part"], r["compile"], r["precision"]): r
             for r in report["results"]}  # fmt: skip
    for name, info in report["generators"].items():
        for part in PARTS:
            cells = " ".join(f"{_cell(index.get((name, part, m, p))):>22}" for m, p in columns)
            lines.append(f"{name:>12} {part:>6} {info['proposals']:>3} {cells}")
    diffs = [r for r in report["results"] if r["status"] == "ok" and r.get("plan_max_diff_m")
             is not None and (r["compile"], r["precision"]) != ("eager", "fp32")]  # fmt: skip
    if diffs:
        worst = max(diffs, key=lambda r: r["plan_max_diff_m"])
        lines.append(
            f"largest plan difference to fp32 eager: {worst['plan_max_diff_m']:.2e} m "
            f"({worst['generator']} {worst['part']} {worst['compile']}/{worst['precision']})"
        )
    if report["k_sweep"]:
        lines.append("K sweep (module, eager fp32): median (p90) ms")
        names = list(dict.fromkeys(r["generator"] for r in report["k_sweep"]))
        lines.append(f"{'K':>5} " + " ".join(f"{n:>22}" for n in names))
        sweep = {(r["generator"], r["proposals"]): r for r in report["k_sweep"]}
        for k in report["k_sweep_values"]:
            lines.append(f"{k:>5} " + " ".join(f"{_cell(sweep.get((n, k))):>22}" for n in names))
    for r in report["ratios"]:
        if r["table"] == "results":
            lines.append(f"diffusion / drift, {r['part']} {r['compile']}/{r['precision']}: "
                         f"×{r['diffusion_over_drift']:.2f}")  # fmt: skip
    failed = [c for c in report["compile"] if "failed" in c]
    for c in failed:
        lines.append(f"compile {c['mode']}/{c['precision']} {c['target']} failed: {c['failed']}")
    return "\n".join(lines)
