"""What ``drift-bench latency`` times: planners (random-init and seeded, or trained runs), their
fixed inputs, α rows and noise, and the proposal-module callable (condition tokens + generator +
Aggregation Head, as DriftPlanner.forward after the encoder)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from drift.errors import DriftError

# the default subjects: the paper's comparison (DRIFT, the DiffusionDrive-style baseline, the
# no-generator regression); which of them the K sweep covers is the generator's own capability
# (``decodes_proposals``), not a name list
GENERATORS = ("drift", "diffusion", "none")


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
    from drift.registry import GENERATORS

    cfg = base.copy()
    cfg.model.generator.name = generator
    if k is not None:
        inf = cfg.model.inference
        alphas, counts = scaled_counts(list(inf.alphas), list(inf.counts), k)
        inf.alphas, inf.counts = alphas, counts
        # a generator whose K is a constructor argument (its count_arg contract, registry.py)
        count_arg = getattr(GENERATORS.get(generator), "count_arg", None)
        if count_arg is not None:
            cfg.model.generator.args.setdefault(generator, {})
            cfg.model.generator.args[generator][count_arg] = int(k)
    return cfg


def inputs(cfg: DictConfig, device: torch.device, seed: int) -> dict[str, torch.Tensor]:
    """A synthetic batch of 1 with the model's keys (drift/train/data.py): frames (1, 4, 3, H, W)
    in [0, 1] at the profile's frame size, a "straight" command, ego (vx, vy, ax, ay), and the
    BEV raster (1, C, H, W) when the encoder reads one (:func:`bev_raster`)."""
    height, width = frame_size(cfg)
    generator = torch.Generator().manual_seed(seed)
    batch = {
        "frames": torch.rand(1, 4, 3, height, width, generator=generator).to(device),
        "command": torch.tensor([[0.0, 1.0, 0.0, 0.0]], device=device),
        "ego": torch.tensor([[8.0, 0.0, 0.5, 0.0]], device=device),
    }
    return bev_raster(cfg, batch, 1, generator)


# share of the pixels set in a synthetic BEV raster: of the order of the road layer of a real one
BEV_FILL = 0.1


def bev_raster(
    cfg: DictConfig, batch: dict, batch_size: int, generator: torch.Generator
) -> dict[str, torch.Tensor]:
    """``batch`` with a random 0/1 ``bev`` raster (B, C, H, W) of the encoder's spec added when
    the planner reads one (drawn after every other input, so the other inputs stay the same)."""
    from drift.model.build import planner_class

    spec = planner_class(cfg).inputs(cfg.model).get("bev")
    if spec is not None:
        raster = torch.rand(batch_size, *spec.shape, generator=generator) < BEV_FILL
        batch["bev"] = raster.float().to(batch["command"].device)
    return batch


def fixed_noise(generator: torch.nn.Module, k: int, seed: int, device: torch.device):  # noqa: ANN202
    dim = getattr(generator, "noise_dim", None)
    if dim is None:
        return None
    gen = torch.Generator().manual_seed(seed + 1)
    return torch.randn(1, k, int(dim), generator=gen).to(device)


def parameter_count(module: torch.nn.Module | None) -> int:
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
        encoder = parameter_count(m.encoder) + parameter_count(m.scene_projection)
        module = (
            parameter_count(m.conditions)
            + parameter_count(m.generator)
            + parameter_count(m.aggregator)
        )
        return {"total": encoder + module, "encoder": encoder, "module": module,
                "generator": parameter_count(m.generator), "aggregator": parameter_count(m.aggregator)}  # fmt: skip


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
        subject.alpha = model.proposal_alpha(1)  # the planner's own proposal set
        subject.noise = fixed_noise(model.generator, subject.k, seed, device)
        subjects.append(subject)
    return subjects


def load_run(run_dir: str | Path, overrides: Sequence[str], device: torch.device,
             seed: int) -> Subject:  # fmt: skip
    """A trained run's planner (final weights, strictly checked), loaded by the one loader
    drift-predict uses (drift.model.checkpoint.load_planner)."""
    from drift.model.checkpoint import load_planner

    cfg, model, _ = load_planner(run_dir, list(overrides))
    if not getattr(model, "proposes", False):  # the planner contract's flag (registry.py)
        raise DriftError(f"{run_dir}: planner {cfg.model.planner!r} has no proposal module to time")
    model.to(device).eval()
    name = str(cfg.model.generator.name)
    subject = Subject(name, name, cfg, model, str(run_dir))
    subject.alpha = model.proposal_alpha(1)
    subject.noise = fixed_noise(model.generator, subject.k, seed, device)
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
    return generator, alpha, fixed_noise(generator, k, seed, device), weights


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
