"""Typed configs (dataclasses → OmegaConf structured, struct mode) and the profiles.

A profile is a function returning a :class:`Config` (big_vision style); its docstring states
the expected runtime and result on named hardware. ``--set a.b=c`` overrides are merged on top;
unknown keys, wrong types, unknown registry names and values outside a field's declared range
(``ranged(default, interval)``, drift/ranges.py) fail at parse time with one line.

Plug-in configs come from the registries: each loss registers its own config dataclass with
itself (``LOSSES.register(name, config=...)``, in its file under components/losses/ or in an
installed plug-in package, drift/registry.py), and :func:`schema` puts it in ``losses.<name>``;
this module imports no component. Keys renamed since runs were written (``RENAMED``) are
mapped in one place: a saved config.yaml is upgraded on read (:func:`saved_config`) and config
hashes are taken under the old names (:func:`hash_form`).

Over 400 lines: the whole core schema with each default's source next to it (about 200 lines
of fields and comments), the three documented profiles (about 100) and the one loading path
every command shares (schema assembly, renamed keys, overrides, validation); split further, a
default and the check of its value would live in different files. The ``data.*`` dataclasses
are in drift/data/config.py.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Callable
from dataclasses import dataclass, field, make_dataclass
from typing import Any

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from drift.data.config import DataConfig, SplitSpec
from drift.errors import ConfigError
from drift.executors.config import ExecutorConfig
from drift.ranges import (
    COUNT,
    EPOCHS,
    FRACTION,
    NONNEG,
    NONNEG_COUNT,
    POSITIVE,
    SEED,
    one_of,
    ranged,
)

# the stage-weight key of the generator's own proposal loss (LossesConfig); written "drift"
# before issue 14, which RENAMED maps
PROPOSAL = "proposal"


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
    train_alpha: str = one_of("uniform", ("uniform", "inference_mix"))
    inference: InferenceConfig = field(default_factory=InferenceConfig)
    # architecture, unlike model.inference: the α groups the planner is built for (the learned
    # Aggregation Head's per-α query pools; a fixed-slot generator's slot α, alphas × counts);
    # a run directory from before this key held them in model.inference (upgrade() copies it)
    alpha_groups: InferenceConfig = field(default_factory=InferenceConfig)


@dataclass
class LossesConfig:
    """The core of ``losses``: the stage weights. Each loss's own section ``losses.<name>`` is
    the config dataclass it registers with (``LOSSES.register(name, config=...)``), collected
    by :func:`schema`. A weight names a loss, or ``proposal``: the generator's own proposal loss
    (its ``proposal_loss``: drift for `drift`, diffusion for `diffusion`, none for `none`)."""

    # paper §IV-B: stage 1 drift only (weight 1); stage 2 1·traj + 0.1·drift + 0.2·road
    stage1_weights: dict[str, float] = ranged(lambda: {PROPOSAL: 1.0}, NONNEG)
    stage2_weights: dict[str, float] = ranged(
        lambda: {"trajectory": 1.0, PROPOSAL: 0.1, "road": 0.2}, NONNEG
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
    stage1_encoder: str = one_of("frozen", ("frozen", "frozen_if_pretrained", "trainable"))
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
    # no network by default (ecosystem.md); the run goes to <run dir>/wandb/ (train/tracking.py)
    wandb_mode: str = one_of("offline", ("offline", "online"))
    wandb_project: str = "drift"
    log_every_n_steps: int = ranged(10, COUNT)
    # a fraction (≤ 1) or a count (> 1) of batches per epoch (debugging)
    limit_train_batches: float = ranged(1.0, POSITIVE)
    predict_batch_size: int = ranged(64, COUNT)


@dataclass
class Config:
    profile: str = "cpu"
    seed: int = ranged(0, SEED)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    losses: LossesConfig = field(default_factory=LossesConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    # where the work runs: local processes, SLURM jobs or Ray tasks (drift/executors/config.py)
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)


STAGE_WEIGHTS = tuple(f.name for f in dataclasses.fields(LossesConfig))


# ---- the schema: Config with one losses section per registered loss -------------------------
_SCHEMAS: dict[tuple, type] = {}


def loss_sections() -> list[tuple[str, type]]:
    """(name, config dataclass) of every registered loss: those of components/losses/ in its
    import order (components/losses/__init__.py: config.yaml and config hashes keep their
    layout), then plug-in losses by name, so no import order changes a config's layout."""
    from drift.registry import LOSSES

    configs = LOSSES.configs()
    missing = sorted(set(LOSSES.names()) - set(configs))
    if missing:
        raise ConfigError(
            f"loss {missing[0]!r} is registered without a config: register it with "
            "LOSSES.register(name, config=<its dataclass>)"
        )
    own = [n for n in configs if LOSSES.get(n).__module__.startswith(f"{LOSSES.package}.")]
    return [(n, configs[n]) for n in own + sorted(set(configs) - set(own))]


def schema() -> type[Config]:
    """The full config dataclass: :class:`Config` whose ``losses`` holds a section per
    registered loss (its own config dataclass) before the stage weights. Built once per set of
    losses; named ``drift.config.Schema`` (module ``__getattr__``) so a config pickles."""
    sections = tuple(loss_sections())
    if sections not in _SCHEMAS:
        hints = typing.get_type_hints(LossesConfig)
        weights = [
            (f.name, hints[f.name], field(default_factory=f.default_factory, metadata=f.metadata))
            for f in dataclasses.fields(LossesConfig)
        ]
        losses = make_dataclass(
            "SchemaLosses", [(n, c, field(default_factory=c)) for n, c in sections] + weights
        )
        full = make_dataclass(
            "Schema", [("losses", losses, field(default_factory=losses))], bases=(Config,)
        )
        for cls in (losses, full):
            cls.__module__ = __name__
            cls.__qualname__ = cls.__name__
        _SCHEMAS.clear()
        _SCHEMAS[sections] = full
    return _SCHEMAS[sections]


def __getattr__(name: str) -> type:  # PEP 562: pickle finds the built schema classes by name
    if name == "Schema":
        return schema()
    if name == "SchemaLosses":
        return typing.get_type_hints(schema())["losses"]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# Keys renamed since run directories were written: (section, old key, new key). A saved
# config.yaml is read through upgrade() (saved_config: the one place old names are mapped), and
# config hashes are taken with the old names (hash_form), so a run directory or grid cell from
# before a rename loads, predicts and is found as before.
RENAMED = (
    ("stage1_weights", "drift", PROPOSAL),  # issue 14: "drift" meant the proposal loss
    ("stage2_weights", "drift", PROPOSAL),
)


def _rename(data: dict, direction: int) -> dict:
    losses = data.get("losses")
    for section, *names in RENAMED:
        old, new = names[::direction]
        weights = losses.get(section) if isinstance(losses, dict) else None
        if isinstance(weights, dict) and old in weights and new not in weights:
            losses[section] = {new if k == old else k: v for k, v in weights.items()}
    return data


def _alpha_groups(data: dict, direction: int) -> dict:
    """model.alpha_groups of a config from before it was a key: the trained model.inference
    (direction 1); for the hash (direction -1) it is left out where it equals model.inference."""
    model = data.get("model")
    if not isinstance(model, dict) or not isinstance(model.get("inference"), dict):
        return data
    if direction == 1 and "alpha_groups" not in model:
        model["alpha_groups"] = dict(model["inference"])
    elif direction == -1 and model.get("alpha_groups") == model["inference"]:
        del model["alpha_groups"]
    return data


def upgrade(data: dict) -> dict:
    """A saved config (plain dict) with renamed keys under their current names, in place."""
    return _alpha_groups(_rename(data, 1), 1)


# Keys that choose how a result is computed, never the result (each is checked to give the same
# output both ways by its tests): left out of config hashes, so switching one orphans no run.
EXECUTION_ONLY = (
    (
        "data",
        "curation",
        "pdm_closed",
    ),  # fast / reference PDM-Closed (tests/test_pdm_closed_fast.py)
    ("executor",),  # local / SLURM / Ray (tests/test_executors.py: the same tables)
)


def _drop_execution_only(data: dict) -> dict:
    for *path, key in EXECUTION_ONLY:
        section: Any = data
        for name in path:
            section = section.get(name) if isinstance(section, dict) else None
        if isinstance(section, dict):
            section.pop(key, None)
    return data


def _proposal_loss(data: dict) -> str | None:
    """The proposal loss of the config's generator (drift/train/module.py proposal_loss)."""
    from drift.registry import GENERATORS

    name = data.get("model", {}).get("generator", {}).get("name")
    if name not in GENERATORS.names():
        return None
    return getattr(GENERATORS.get(name), "proposal_loss", "drift")


def _drop_unweighted_losses(data: dict) -> dict:
    """Leave out ``losses.<name>`` of a loss whose config says ``hashed_when_unweighted = False``
    (a ClassVar: a loss added after runs were hashed) while no stage weight names it: then its
    section is read by nothing, and registering the loss changes no existing config hash."""
    losses = data.get("losses")
    if not isinstance(losses, dict):
        return data
    weighted = {k for s in STAGE_WEIGHTS if isinstance(losses.get(s), dict) for k in losses[s]}
    if PROPOSAL in weighted:  # the generator's own loss, weighted as `proposal`
        weighted.add(_proposal_loss(data))
    for name, config in loss_sections():
        if not getattr(config, "hashed_when_unweighted", True) and name not in weighted:
            losses.pop(name, None)
    return data


def hash_form(data: dict) -> dict:
    """A resolved config (plain dict) with renamed keys under their first names and the
    :data:`EXECUTION_ONLY` keys and unweighted new loss sections (:func:`_drop_unweighted_losses`)
    left out, in place: what config hashes are taken of, so a rename, an execution switch or a
    new loss changes no run's hash."""
    return _drop_unweighted_losses(_drop_execution_only(_alpha_groups(_rename(data, -1), -1)))


def saved_config(saved: DictConfig) -> DictConfig:
    """A run's config.yaml (loaded) merged into the schema, old key names upgraded: the run's
    resolved config as it trained (OmegaConf errors propagate to the caller's message)."""
    data = upgrade(OmegaConf.to_container(saved, resolve=False))
    return structured(OmegaConf.merge(OmegaConf.structured(schema()), data))


# ---- profiles ---------------------------------------------------------------------------------
def smoke() -> Config:
    """CI and tests: a few hundred embedded scenes, tiny images.

    Expected: building all 350 curated scenes takes about 4 minutes on a 2-core CPU (about
    1 minute with ``data.curation.enabled=false``); every later grid end to end in about a minute.
    """
    cfg = schema()(profile="smoke")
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
    return schema()(profile="cpu")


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
    cfg = schema()(profile="paper")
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
    # one GPU and 16 cores per cell, 24 h jobs that checkpoint and requeue (docs/cluster.md:
    # a stage of 50 epochs of ViT-L over navtrain is longer than most partitions' time limit)
    cfg.executor.slurm.gpus_per_node = 1
    cfg.executor.slurm.cpus_per_task = 16
    cfg.executor.slurm.mem_gb = 64
    cfg.executor.slurm.time_min = 24 * 60
    cfg.executor.slurm.max_requeues = 20
    cfg.executor.ray.num_gpus = 1.0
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
    # loss-keyed maps: any loss may get a weight (losses.stage1_weights.road=0.1, values stay
    # typed float); validate() checks each key names a loss or `proposal`
    for stage in STAGE_WEIGHTS:
        OmegaConf.set_struct(cfg.losses[stage], False)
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

    check_ranges(cfg, schema())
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
    from drift.registry import PLANNERS

    if cfg.model.planner not in PLANNERS:
        raise ConfigError(
            f"model.planner={cfg.model.planner!r}; valid: {', '.join(PLANNERS.names())}"
        )
    check_stage_weights(cfg)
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


def check_stage_weights(cfg: DictConfig) -> None:
    """Every stage weight names ``proposal`` or a loss; none names the generator's proposal
    loss a second time (``proposal`` and its own name: the old key ``drift`` is ``proposal``)."""
    from drift.registry import GENERATORS

    own = getattr(GENERATORS.get(cfg.model.generator.name), "proposal_loss", None)
    losses = loss_names(cfg)
    for stage in STAGE_WEIGHTS:
        names = list(cfg.losses[stage])
        for name in names:
            if name != PROPOSAL and name not in losses:
                raise ConfigError(
                    f"losses.{stage}.{name}: no loss {name!r}; a weight names {PROPOSAL!r} (the "
                    f"generator's own loss) or a loss: {', '.join(losses)}"
                )
        if PROPOSAL in names and own in names:
            raise ConfigError(
                f"losses.{stage} weights loss {own!r} twice: as itself and as {PROPOSAL!r} "
                f"(generator {cfg.model.generator.name!r}'s own loss); keep one ({PROPOSAL!r} "
                "was called 'drift' before issue 14)"
            )


def loss_names(cfg: DictConfig) -> list[str]:
    """The loss sections of ``cfg.losses`` (every key but the stage weights)."""
    return [str(k) for k in cfg.losses if k not in STAGE_WEIGHTS]


def to_yaml(cfg: DictConfig) -> str:
    return OmegaConf.to_yaml(cfg, resolve=True)
