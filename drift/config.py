"""Typed configs (dataclasses → OmegaConf structured, struct mode) and the profiles.

A profile is a function returning a :class:`Config` (big_vision style); its docstring states
the expected runtime and result on named hardware. ``--set a.b=c`` overrides are merged on top;
unknown keys, wrong types and unknown registry names fail at parse time with one line.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from drift.errors import ConfigError


@dataclass
class SplitSpec:
    """One split a profile needs: built on demand when missing from the data directory."""

    split: str = "train"
    scenes: int = 100
    seed: int = 0


@dataclass
class SynthConfig:
    """The embedded SUMO benchmark (sumo.md). Defaults are the `cpu` profile's."""

    networks: list[str] = field(default_factory=lambda: ["DRT", "A10KW", "bs3d", "fkk_in"])
    region_cell_m: float = 400.0  # side of the square cells assigned to train / val / test
    split_fractions: list[float] = field(default_factory=lambda: [0.7, 0.1, 0.2])  # of cells
    shard_size: int = 100  # scenes per shard = per SUMO simulation
    warmup_s: float = 60.0  # traffic builds up before scenes are taken
    sim_duration_s: float = 360.0  # simulated seconds per shard after warm-up
    trips_per_km_hour: float = 400.0  # departures per km of in-region road per hour
    through_fraction: float = (
        0.25  # trips entering / leaving the region: crossing, oncoming traffic
    )
    stop_probability: float = 0.05  # vehicles that stop on the lane 20–90 s (stopped ahead)
    pedestrians_per_km_hour: float = 150.0  # walkers on sidewalks where the network has them
    scenes_per_run: int = (
        2  # consecutive scenes 0.5 s apart per ego: predecessor for 2-frame comfort
    )
    max_runs_per_vehicle: int = 2  # diversity: at most this many runs per simulated ego
    min_run_gap_s: float = 8.0  # two runs of one ego are at least this far apart
    straight_max_fraction: float = 0.5  # command balance: at most this share of straight scenes
    stationary_max_fraction: float = 0.15  # at most this share of scenes with the ego standing
    allow_turnarounds: bool = False  # keep windows in which the ego makes a U-turn (> 150°)
    # near-trivial prefilter: the human within this of constant velocity over 4 s is skipped
    # (on val: 67 % of windows, 90 % of them with CV PDMS ≥ 0.8; 0 keeps them)
    trivial_deviation_m: float = 1.0
    max_lateral_accel: float = 4.0  # m/s²: windows above it are SUMO artifacts (comfort bound 4.89)
    agent_radius_m: float = 80.0  # annotated agents within this radius of the ego, per frame


@dataclass
class CurationConfig:
    """Build-time metric-cache fields and navtest-style curation (drift/scoring/curation.py)."""

    metric_cache: bool = True  # run PDM-Closed per scene at build time (NAVSIM's metric cache)
    enabled: bool = True  # drop scenes the human fails and near-trivial ones
    drop_human_failures: bool = True  # human NC, DAC or TTC below 1: a simulation artifact
    # near-trivial: constant velocity already scores this. Chosen on val (`drift-data
    # curation-stats`, 400 uncurated val scenes): 0.8 keeps 21 % with CV PDMS 0.21 and human
    # 0.91 on the kept, near navtest's CV 20.6 and human 94.8 (NAVSIM paper, Table 1)
    cv_max_pdms: float = 0.8


@dataclass
class DataConfig:
    source: str = "synth"  # registry SOURCES
    root: str = "data"  # data directory; `--data-dir` or DRIFT_DATA change it
    image_width: int = 160  # camera frames: CAM_F0 intrinsics scaled to this width (16:9)
    splits: list[SplitSpec] = field(
        default_factory=lambda: [
            SplitSpec("train", 10000, 0),
            SplitSpec("val", 1000, 0),
            SplitSpec("test", 2000, 0),
        ]
    )
    synth: SynthConfig = field(default_factory=SynthConfig)
    curation: CurationConfig = field(default_factory=CurationConfig)


@dataclass
class Config:
    profile: str = "cpu"
    seed: int = 0
    data: DataConfig = field(default_factory=DataConfig)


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
    return cfg


def cpu() -> Config:
    """The default: embedded benchmark, about 10k train / 1k val / 2k test scenes at 160×90.

    Expected on a 2-core CPU (measured with `drift-data build`, see README): about 10 minutes per
    1,000 curated scenes with 2 workers (PDM-Closed and curation at build time; 43 s per 1,000
    without them), so about 2 hours for all 13k scenes; about 2.5 GB on disk (190 KB per scene).
    """
    return Config(profile="cpu")


def paper() -> Config:
    """The paper's protocol on real NAVSIM data (navtrain → navtest): needs the NAVSIM adapter.

    The `navsim` source is a later issue; until it lands this profile fails at build time with
    the list of registered sources. Expected GPU time: see the paper reproduction issue.
    """
    cfg = Config(profile="paper")
    cfg.data.source = "navsim"
    cfg.data.image_width = 512
    cfg.data.splits = [
        SplitSpec("navtrain", 103288, 0),
        SplitSpec("navtest", 12146, 0),
    ]  # navsim.md §1.7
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
    cfg = OmegaConf.structured(PROFILES[profile]())
    OmegaConf.set_struct(cfg, True)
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
    validate(cfg)
    return cfg


def validate(cfg: DictConfig) -> None:
    """Checks that need more than types: registry names and value ranges."""
    from drift.registry import SOURCES

    if cfg.data.source not in SOURCES:
        valid = ", ".join(SOURCES.names())
        raise ConfigError(
            f"unknown source {cfg.data.source!r} in data.source; valid sources: {valid}"
        )
    if cfg.data.image_width < 16 or cfg.data.image_width % 16:
        raise ConfigError(
            f"data.image_width={cfg.data.image_width}: must be a multiple of 16, at least 16"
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
