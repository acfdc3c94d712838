"""Typed configs (dataclasses → OmegaConf structured, struct mode) and the profiles.

A profile is a function returning a :class:`Config` (big_vision style); its docstring states
the expected runtime and result on named hardware. ``--set a.b=c`` overrides are merged on top;
unknown keys, wrong types, unknown registry names and values outside a field's declared range
(``ranged(default, interval)``, drift/ranges.py) fail at parse time with one line.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from drift.errors import ConfigError
from drift.ranges import (
    COUNT,
    EPOCHS,
    FRACTION,
    INT32_MAX,
    NONNEG,
    NONNEG_COUNT,
    POSITIVE,
    SEED,
    ranged,
)


@dataclass
class SplitSpec:
    """One split a profile needs: built on demand when missing from the data directory."""

    split: str = "train"
    scenes: int = ranged(100, COUNT)
    seed: int = ranged(0, SEED)


@dataclass
class SynthConfig:
    """The embedded SUMO benchmark (sumo.md). Defaults are the `cpu` profile's."""

    networks: list[str] = field(default_factory=lambda: ["DRT", "A10KW", "bs3d", "fkk_in"])
    # side of the square cells assigned to train / val / test
    region_cell_m: float = ranged(400.0, POSITIVE)
    # of each network's street km (and, as near as its cells allow, of its traffic lights)
    split_fractions: list[float] = ranged(lambda: [0.7, 0.1, 0.2], POSITIVE)
    shard_size: int = ranged(100, COUNT)  # at most this many scenes per shard = per SUMO simulation
    warmup_s: float = ranged(60.0, NONNEG)  # traffic builds up before scenes are taken
    sim_duration_s: float = ranged(360.0, POSITIVE)  # simulated seconds per shard after warm-up
    # departures per km of in-region road per hour
    trips_per_km_hour: float = ranged(400.0, POSITIVE)
    # trips entering / leaving the region: crossing, oncoming traffic
    through_fraction: float = ranged(0.25, FRACTION)
    # vehicles that stop on the lane 20–90 s (stopped ahead)
    stop_probability: float = ranged(0.05, FRACTION)
    # walkers on sidewalks where the network has them
    pedestrians_per_km_hour: float = ranged(150.0, NONNEG)
    # consecutive scenes 0.5 s apart per ego: predecessor for 2-frame comfort
    scenes_per_run: int = ranged(2, COUNT)
    # diversity: at most this many runs per simulated ego
    max_runs_per_vehicle: int = ranged(2, COUNT)
    min_run_gap_s: float = ranged(8.0, NONNEG)  # two runs of one ego are at least this far apart
    # command balance: at most this share of straight scenes
    straight_max_fraction: float = ranged(0.5, FRACTION)
    # at most this share of scenes with the ego standing
    stationary_max_fraction: float = ranged(0.15, FRACTION)
    allow_turnarounds: bool = False  # keep windows in which the ego makes a U-turn (> 150°)
    # near-trivial prefilter: the human within this of constant velocity over 4 s is skipped
    # (on val: 67 % of windows, 90 % of them with CV PDMS ≥ 0.8; 0 keeps them)
    trivial_deviation_m: float = ranged(1.0, NONNEG)
    # m/s²: windows above it are SUMO artifacts (comfort bound 4.89)
    max_lateral_accel: float = ranged(4.0, POSITIVE)
    # annotated agents within this radius of the ego, per frame
    agent_radius_m: float = ranged(80.0, POSITIVE)


@dataclass
class CurationConfig:
    """Build-time metric-cache fields and navtest-style curation (drift/scoring/curation.py)."""

    metric_cache: bool = True  # run PDM-Closed per scene at build time (NAVSIM's metric cache)
    enabled: bool = True  # drop scenes the human fails and near-trivial ones
    drop_human_failures: bool = True  # human NC, DAC or TTC below 1: a simulation artifact
    # near-trivial: constant velocity already scores this. Chosen on val (`drift-data
    # curation-stats`, 400 uncurated val scenes): 0.8 keeps 21 % with CV PDMS 0.21 and human
    # 0.91 on the kept, near navtest's CV 20.6 and human 94.8 (NAVSIM paper, Table 1)
    cv_max_pdms: float = ranged(0.8, FRACTION)
    # the splits the metric cache and curation apply to: evaluation splits, like navtest. A
    # training split only needs the expert, the map and the images (NAVSIM trains on navtrain
    # without PDM-Closed), and skipping them makes the cpu train build ~15× faster
    splits: list[str] = field(default_factory=lambda: ["val", "test", "navtest"])


@dataclass
class NavsimConfig:
    """The real NAVSIM data (navsim.md §1–2; `drift-data build --source navsim`, README
    "Real NAVSIM data"). Paths default to NAVSIM's own environment variables."""

    openscene_root: str = "${oc.env:OPENSCENE_DATA_ROOT,''}"  # holds navsim_logs/, sensor_blobs/
    maps_root: str = (
        "${oc.env:NUPLAN_MAPS_ROOT,''}"  # nuplan-maps-v1.0.json, <location>/<v>/map.gpkg
    )
    sensor_root: str = ""  # default: <openscene_root>/sensor_blobs
    # split → NAVSIM scene-filter YAML (train_test_split/scene_filter/<split>.yaml of the devkit)
    filters: dict[str, str] = field(
        default_factory=lambda: {
            s: "${oc.env:NAVSIM_DEVKIT_ROOT,''}/navsim/planning/script/config/common/"
            f"train_test_split/scene_filter/{s}.yaml"
            for s in ("navtrain", "navtest", "navmini")
        }
    )
    data_splits: dict[str, str] = field(default_factory=dict)  # extra split → trainval|test|mini
    # rows cut at top and bottom of the 1920×1080 frame before resizing (at most 539: 2 rows left)
    crop_rows: int = ranged(0, "[0, 539]")
    # 0: nuPlan's aspect after the crop (16:9 without one)
    image_height: int = ranged(0, NONNEG_COUNT)


@dataclass
class DataConfig:
    source: str = "synth"  # registry SOURCES
    root: str = "data"  # data directory; `--data-dir` or DRIFT_DATA change it
    # camera frames: CAM_F0 intrinsics scaled to this width (16:9)
    image_width: int = ranged(160, f"[16, {INT32_MAX}]")
    splits: list[SplitSpec] = field(
        default_factory=lambda: [
            SplitSpec("train", 10000, 0),
            SplitSpec("val", 1000, 0),
            SplitSpec("test", 2000, 0),
        ]
    )
    synth: SynthConfig = field(default_factory=SynthConfig)
    navsim: NavsimConfig = field(default_factory=NavsimConfig)
    curation: CurationConfig = field(default_factory=CurationConfig)


@dataclass
class ComponentConfig:
    """A registered component: its registry name, and constructor arguments per registered name
    (so ``model.generator.name=none`` swaps the part and its arguments together)."""

    name: str = ""
    args: dict[str, dict[str, Any]] = field(default_factory=dict)


@dataclass
class InferenceConfig:
    """The fixed proposal set at inference (paper §III-D, §IV-B): 32 at α = 0.5, 16 at α = 0.9."""

    alphas: list[float] = ranged(lambda: [0.5, 0.9], FRACTION)
    counts: list[int] = ranged(lambda: [32, 16], COUNT)


@dataclass
class ModelConfig:
    # "drift": encoder + generator + aggregator (paper §III); "ego_mlp": NAVSIM's EgoStatusMLP
    # baseline (navsim.md §5.1), trained by the same pipeline (one stage, trajectory loss)
    planner: str = "drift"
    # planner width D of every token (scene tokens are projected to it)
    dim: int = ranged(128, COUNT)
    latent_dim: int = ranged(8, "[1, 16]")  # paper §IV-A: PCA 16 → 8 (8 waypoints × 2 = 16)
    encoder: ComponentConfig = field(
        default_factory=lambda: ComponentConfig(
            "cnn", {"cnn": {"dim": 128, "channels": [16, 32, 64, 128], "frames": 2}}
        )
    )
    generator: ComponentConfig = field(
        default_factory=lambda: ComponentConfig("drift", {"drift": {"blocks": 2, "heads": 4}})
    )
    aggregator: ComponentConfig = field(
        default_factory=lambda: ComponentConfig("learned", {"learned": {"blocks": 2, "heads": 4}})
    )
    train_proposals: int = ranged(32, COUNT)  # paper §IV-B: 32 proposals per scene in both stages
    # paper §IV-B: α ~ U[0, 1] per proposal in training; "inference_mix" trains on the inference set
    train_alpha: str = "uniform"
    inference: InferenceConfig = field(default_factory=InferenceConfig)


@dataclass
class DriftLossConfig:
    """Latent drift field (paper §III-C; methods.md §1.10 lists the open choices)."""

    enabled: bool = True
    # paper §III-C: "RBF kernel at temperature τ": exp(−d²/τ); "laplace" is the original
    # Drifting Models kernel exp(−d/τ) (methods.md §0.1)
    kernel: str = "rbf"
    # paper §III-C: "Sinkhorn symmetrization"; "geometric" is the one-step geometric mean of the
    # original Drifting code (methods.md §1.3)
    normalization: str = "sinkhorn"
    # methods.md §1.8: 20 in the Sinkhorn-Drifting reference code
    sinkhorn_iters: int = ranged(20, COUNT)
    # Drifting Models' temperatures on mean-1 distances (methods.md §1.3); the paper sums over
    # "multiple temperatures" without naming them
    temperatures: list[float] = ranged(lambda: [0.02, 0.05, 0.2], POSITIVE)
    # paper §III-C formula: row-normalized positive / negative centroids; "official" is the
    # cross-weighted Algorithm 2 of Drifting Models (methods.md §1.2)
    weighting: str = "paper"
    self_mask: bool = True  # a proposal is not its own negative (methods.md §1.2)


@dataclass
class TrajectoryLossConfig:
    enabled: bool = True
    # methods.md §4: Drive-JEPA calls its arc-length L1 with 5.0
    gamma: float = ranged(5.0, POSITIVE)
    wrap_heading: bool = False  # plain θ difference as Drive-JEPA (components/losses/trajectory.py)
    # paper Eq. traj_loss: per pose the L1 norm |Δx| + |Δy| + |Δθ|; "drive_jepa" is Drive-JEPA's
    # mean over the three channels (methods.md §4), a third of the paper's scale
    reduction: str = "paper"


@dataclass
class RoadLossConfig:
    enabled: bool = True  # the `losses.road.enabled=off` ablation (paper Table IV)
    # paper Eq. road_loss leaves the values open; defended in components/losses/road.py
    m_safe: float = ranged(0.5, NONNEG)
    m_soft: float = ranged(1.0, POSITIVE)
    epsilon: float = ranged(0.1, POSITIVE)
    # None: r(0) + q(0), the largest inside value (monotone)
    c_out: float | None = ranged(None, NONNEG)


@dataclass
class DiffusionLossConfig:
    """DiffusionDrive's loss of the `diffusion` generator (components/losses/diffusion.py); it
    takes the drift loss's place and weights in the stages (drift/train/module.py)."""

    enabled: bool = True
    # methods.md §2.4: focal loss on the nearest anchor, weight 10
    cls_weight: float = ranged(10.0, NONNEG)
    # methods.md §2.4: L1 on that mode's regression, weight 8
    reg_weight: float = ranged(8.0, NONNEG)
    focal_gamma: float = ranged(2.0, NONNEG)  # methods.md §2.4: sigmoid focal loss γ = 2
    focal_alpha: float = ranged(0.25, FRACTION)  # methods.md §2.4: sigmoid focal loss α = 0.25


@dataclass
class LossesConfig:
    trajectory: TrajectoryLossConfig = field(default_factory=TrajectoryLossConfig)
    drift: DriftLossConfig = field(default_factory=DriftLossConfig)
    road: RoadLossConfig = field(default_factory=RoadLossConfig)
    diffusion: DiffusionLossConfig = field(default_factory=DiffusionLossConfig)
    # paper §IV-B: stage 1 drift only (weight 1); stage 2 1·traj + 0.1·drift + 0.2·road
    stage1_weights: dict[str, float] = ranged(lambda: {"drift": 1.0}, NONNEG)
    stage2_weights: dict[str, float] = ranged(
        lambda: {"trajectory": 1.0, "drift": 0.1, "road": 0.2}, NONNEG
    )


@dataclass
class TrainConfig:
    # paper §IV-B: 50 + 50 (paper profile). cpu: 2 + 4 fits the component table's four trainings
    # (two at a time, 1 thread each) in the 45-minute budget on 2 cores: ~0.7 s per stage-1 step
    # and ~0.8 s per stage-2 step of 10k/32 = 312 steps per epoch (README "Measured" also has
    # earlier 3 + 8 runs)
    stage1_epochs: int = ranged(2, EPOCHS)
    stage2_epochs: int = ranged(4, EPOCHS)
    batch_size: int = ranged(32, COUNT)
    # 0 trains nothing: the untrained control (tests/test_train.py)
    lr: float = ranged(3e-4, NONNEG)
    # methods.md §1.7: Drifting Models' AdamW weight decay
    weight_decay: float = ranged(0.01, NONNEG)
    # of each stage's steps, linear warm-up before the cosine
    warmup_fraction: float = ranged(0.02, FRACTION)
    # methods.md §1.3: the official Drifting training step clips at 2.0 (0: Lightning clips not)
    grad_clip: float = ranged(2.0, NONNEG)
    # the encoder backbone in stage 1. paper §IV-B: the pretrained ViT is frozen in stage 1, so
    # every row of Table IV trains its encoder for the stage-2 epochs only (w/o Decoder has no
    # stage 1). "frozen" keeps that equal budget for a from-scratch encoder too (its projection
    # to the planner width still learns, as Drive-JEPA's); "frozen_if_pretrained" trains a
    # from-scratch backbone in both stages (then Full DRIFT's encoder gets stage1 + stage2
    # epochs and w/o Decoder's stage2 only: unequal rows); "trainable" never freezes it
    stage1_encoder: str = "frozen"
    shuffle: bool = True  # the train loader's order (off: the DDP-equivalence test)
    # DataLoader workers (0: in the main process; deterministic, low memory)
    num_workers: int = ranged(0, NONNEG_COUNT)
    accelerator: str = "auto"
    devices: int = ranged(1, COUNT)
    num_nodes: int = ranged(1, COUNT)
    strategy: str = "auto"  # "ddp" for multi-GPU / multi-node (Lightning), "ddp_spawn" on CPU
    precision: str = "32-true"
    deterministic: bool = True  # the same seed gives the same scores
    wandb: bool = False  # CSVLogger always; wandb optional (needs the `wandb` extra)
    wandb_mode: str = "offline"  # no network by default (ecosystem.md)
    wandb_project: str = "drift"
    log_every_n_steps: int = ranged(10, COUNT)
    # a fraction (≤ 1) or a count (> 1) of batches per epoch (debugging)
    limit_train_batches: float = ranged(1.0, POSITIVE)
    predict_batch_size: int = ranged(64, COUNT)


STAGE1_ENCODER = ("frozen", "frozen_if_pretrained", "trainable")  # TrainConfig.stage1_encoder


@dataclass
class Config:
    profile: str = "cpu"
    seed: int = ranged(0, SEED)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    losses: LossesConfig = field(default_factory=LossesConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


# ---- profiles ---------------------------------------------------------------------------------
def smoke() -> Config:
    """CI and tests: a few hundred embedded scenes, tiny images.

    Expected: building all 350 curated scenes takes about 4 minutes on a 2-core CPU (about
    1 minute with ``data.curation.enabled=false``); every later grid end to end in about a minute.
    """
    cfg = Config(profile="smoke")
    cfg.data.image_width = 64
    cfg.data.splits = [
        SplitSpec("train", 200, 0),
        SplitSpec("val", 50, 0),
        SplitSpec("test", 100, 0),
    ]
    cfg.data.synth.shard_size = 50
    cfg.data.synth.sim_duration_s = 180.0
    # a tiny model: train → predict → eval of the smoke splits in well under a minute
    cfg.model.dim = 32
    cfg.model.encoder.args = {"cnn": {"dim": 32, "channels": [8, 16, 32], "frames": 2}}
    cfg.model.generator.args = {"drift": {"blocks": 1, "heads": 2}}
    cfg.model.aggregator.args = {"learned": {"blocks": 1, "heads": 2}}
    cfg.train.stage1_epochs = 1
    cfg.train.stage2_epochs = 2
    cfg.train.batch_size = 16
    cfg.train.lr = 1e-3
    return cfg


def cpu() -> Config:
    """The default: embedded benchmark, 10k train / 1k val / 2k test scenes at 160×90.

    Expected on a 2-core CPU (measured with `drift-data build`, see README): the 3k curated
    val / test scenes about 10 minutes per 1,000 with 2 workers (PDM-Closed and curation at build
    time); the uncurated train split (no metric cache) 50–70 minutes for 10k (2,000 in 10 min
    18 s on a quiet 2-core AMD EPYC; issue 15 measured 409 s per 1,000; 80 % of it in SUMO's
    simulationStep), so about 1.5 hours in all; about 2.5 GB on disk. Training (drift-train): see README "Measured".
    """
    return Config(profile="cpu")


def paper() -> Config:
    """The paper's protocol on real NAVSIM data: navtrain → navtest (paper §IV, README "Real
    NAVSIM data").

    Needs the downloaded data (``data.navsim.*`` or OPENSCENE_DATA_ROOT, NUPLAN_MAPS_ROOT and
    NAVSIM_DEVKIT_ROOT for the scene filters) and a local V-JEPA 2 ViT-L in HF format:
    ``--set model.encoder.args.vjepa2.weights=DIR`` (e.g. facebook/vjepa2-vitl-fpc64-256, saved
    with ``save_pretrained``; nothing is downloaded at run time).

    Model and data as the paper (§III, §IV-B) and Drive-JEPA, which it follows for the encoder
    input (methods.md §4): the two most recent CAM_F0 frames, 28 rows cut at top and bottom,
    resized to 512 × 256, fed to the ViT at its native 16 × 32 token grid, tokens pooled 2 × 2
    and projected to 256; 50 epochs of stage 1 (frozen ViT, drift loss) and 50 of stage 2 (all
    trainable, 1·traj + 0.1·drift + 0.2·road); 32 training proposals, α ~ U[0, 1]; inference
    32 at α = 0.5 + 16 at α = 0.9; AdamW + cosine.

    Expected: the paper reports 89.6 PDMS and 90.4 EPDMS on navtest (RTX 4090 latency 10.82 ms
    for the proposal module, 66.43 ms for the full model). Not measured here (no NAVSIM data or
    GPU in this project's machines). Estimate: building navtrain's cache reads ~300 GB of
    JPEGs and writes ~160 GB (4 frames of 512 × 256 per scene; 103k scenes), hours on many
    cores; training a ViT-L for 100 epochs over 103k scenes is of the order of days on one GPU
    (NAVSIM's TransFuser takes ~24 h, navsim.md §6); scoring navtest's 12,146 scenes is about an
    hour on 16 cores with ``--workers``.
    """
    cfg = Config(profile="paper")
    cfg.model.dim = 256
    cfg.model.encoder = ComponentConfig(
        "vjepa2",
        {
            "vjepa2": {
                "weights": None,  # a local HF folder: --set model.encoder.args.vjepa2.weights=DIR
                "dim": 256,
                "pool": 2,  # methods.md §4: Drive-JEPA pools the token grid 2 × 2
                "frames": 2,  # methods.md §4: previous + current cam_f0, one tubelet
                "input_shape": "native",  # methods.md §5: true 16 × 32 RoPE grid for 256 × 512
                "native_size": [256, 512],
            }
        },
    )
    cfg.train.stage1_epochs = 50  # paper §IV-B
    cfg.train.stage2_epochs = 50  # paper §IV-B
    cfg.train.batch_size = 64
    cfg.train.lr = 1e-4
    cfg.train.num_workers = 8
    cfg.data.source = "navsim"
    cfg.data.image_width = 512  # methods.md §4: 512 × 256 after the 28-row crop
    cfg.data.navsim.image_height = 256
    cfg.data.navsim.crop_rows = 28  # methods.md §4: [28:-28] of 1080 rows
    cfg.data.splits = [
        SplitSpec("navtrain", 103288, 0),
        SplitSpec("navtest", 12146, 0),
    ]  # navsim.md §1.7: the filters' token counts (the filters decide; counts drive progress)
    return cfg


PROFILES: dict[str, Callable[[], Config]] = {"smoke": smoke, "cpu": cpu, "paper": paper}


def _one_line(exc: OmegaConfBaseException) -> str:
    return str(exc).strip().splitlines()[0]


def load_config(profile: str = "cpu", overrides: list[str] | None = None) -> DictConfig:
    """The profile's config with ``a.b=c`` overrides merged; validated, struct mode on."""
    if profile not in PROFILES:
        raise ConfigError(
            f"unknown profile {profile!r}; valid profiles: {', '.join(sorted(PROFILES))}"
        )
    cfg = structured(OmegaConf.structured(PROFILES[profile]()))
    cfg = apply_overrides(cfg, overrides)
    validate(cfg)
    return cfg


def structured(cfg: DictConfig) -> DictConfig:
    """Struct mode on, except the component arguments: they are open (a new argument of a new
    plug-in needs no schema); validate() checks them against the component's constructor."""
    OmegaConf.set_struct(cfg, True)
    for part in ("encoder", "generator", "aggregator"):
        OmegaConf.set_struct(cfg.model[part].args, False)
    # split-keyed maps: a user's own split needs its filter / data split, e.g.
    # --set data.navsim.filters.mysplit=PATH (values stay typed str)
    OmegaConf.set_struct(cfg.data.navsim.filters, False)
    OmegaConf.set_struct(cfg.data.navsim.data_splits, False)
    return cfg


def apply_overrides(cfg: DictConfig, overrides: list[str] | None) -> DictConfig:
    """``a.b=c`` overrides merged into ``cfg``; a bad one is a one-line ConfigError."""
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(
                f"override {item!r} is not of the form key=value (e.g. data.image_width=128)"
            )
        key = item.split("=", 1)[0]
        try:
            cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist([item]))
        except OmegaConfBaseException as exc:
            raise ConfigError(f"bad override {item!r} for key {key!r}: {_one_line(exc)}") from None
        except TypeError as exc:  # OmegaConf's own merge of a list item into a list node
            raise ConfigError(
                f"bad override {item!r} for key {key!r}: {exc}; set the whole list, e.g. "
                "data.splits='[{split: train, scenes: 2000, seed: 0}, ...]'"
            ) from None
    return cfg


def validate(cfg: DictConfig) -> None:
    """Checks that need more than types: declared value ranges (drift/ranges.py), registry
    names, names that become paths. The one place every built config passes (load_config, and
    every caller that applies overrides to a config), so no command runs on an unchecked one."""
    from drift.names import path_name
    from drift.ranges import check_ranges
    from drift.registry import SOURCES

    check_ranges(cfg, Config)
    for i, spec in enumerate(cfg.data.splits):  # data/<source>/<split>: a folder name
        path_name(spec.split, f"data.splits[{i}].split")

    if cfg.data.source not in SOURCES:
        valid = ", ".join(SOURCES.names())
        raise ConfigError(
            f"unknown source {cfg.data.source!r} in data.source; valid sources: {valid}"
        )
    if cfg.data.image_width < 16 or cfg.data.image_width % 16:
        raise ConfigError(
            f"data.image_width={cfg.data.image_width}: must be a multiple of 16, at least 16"
        )
    from drift.registry import AGGREGATORS, ENCODERS, GENERATORS

    for registry, part in (
        (ENCODERS, cfg.model.encoder),
        (GENERATORS, cfg.model.generator),
        (AGGREGATORS, cfg.model.aggregator),
    ):
        if part.name not in registry:
            raise ConfigError(
                f"unknown {registry.kind} {part.name!r} in model.{registry.kind}.name; "
                f"valid names: {', '.join(registry.names())}"
            )
    from drift.model.planner import check_component_args
    from drift.ranges import check_component_ranges

    for registry, part in (
        (ENCODERS, cfg.model.encoder),
        (GENERATORS, cfg.model.generator),
        (AGGREGATORS, cfg.model.aggregator),
    ):
        args = check_component_args(registry, part)
        check_component_ranges(registry.kind, registry.get(part.name), part.name, args)
    from components.losses.drift_field import KERNELS, NORMALIZATIONS, WEIGHTINGS

    drift_loss = cfg.losses.drift
    for key, valid in (
        ("kernel", KERNELS),
        ("normalization", NORMALIZATIONS),
        ("weighting", WEIGHTINGS),
    ):
        if drift_loss[key] not in valid:
            raise ConfigError(f"losses.drift.{key}={drift_loss[key]!r}; valid: {', '.join(valid)}")
    from components.losses.trajectory import REDUCTIONS

    if cfg.losses.trajectory.reduction not in REDUCTIONS:  # checked before stage 1 starts
        raise ConfigError(
            f"losses.trajectory.reduction={cfg.losses.trajectory.reduction!r}; "
            f"valid: {', '.join(REDUCTIONS)}"
        )
    if cfg.model.planner not in ("drift", "ego_mlp"):
        raise ConfigError(f"model.planner={cfg.model.planner!r}; valid: drift, ego_mlp")
    if cfg.train.stage1_encoder not in STAGE1_ENCODER:
        raise ConfigError(
            f"train.stage1_encoder={cfg.train.stage1_encoder!r}; valid: {', '.join(STAGE1_ENCODER)}"
        )
    if cfg.model.train_alpha not in ("uniform", "inference_mix"):
        raise ConfigError(
            f"model.train_alpha={cfg.model.train_alpha!r}; valid: inference_mix, uniform"
        )
    fractions = list(cfg.data.synth.split_fractions)
    if len(fractions) != 3 or min(fractions) <= 0:
        raise ConfigError(
            f"data.synth.split_fractions={fractions}: need 3 positive numbers (train, val, test)"
        )
    from drift.data.synth.networks import NETWORKS

    for name in cfg.data.synth.networks:
        if name not in NETWORKS:
            raise ConfigError(
                f"unknown network {name!r} in data.synth.networks; valid networks: {', '.join(sorted(NETWORKS))}"
            )


def to_yaml(cfg: DictConfig) -> str:
    return OmegaConf.to_yaml(cfg, resolve=True)
