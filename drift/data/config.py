"""The data part of the config (``data.*``): the splits a profile needs, the embedded SUMO
benchmark, build-time curation and the real NAVSIM data. drift/config.py assembles it with the
model, loss and training parts; kept apart because it is the longest part and its own concern.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from drift.ranges import (
    COUNT,
    FRACTION,
    INT32_MAX,
    NONNEG,
    NONNEG_COUNT,
    POSITIVE,
    SEED,
    one_of,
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
    # m, largest gap between map baseline vertices (nuPlan's are 2–30 cm apart; NAVSIM's route
    # correction reads the nearest vertex): 0 keeps SUMO's sparse shapes, as maps were before
    # (drift/data/synth/sumo_map.py)
    baseline_spacing_m: float = ranged(1.0, NONNEG)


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
    # PDM-Closed at build time: "fast" (drift/scoring/fast/pdm_closed.py, batched) or
    # "reference" (the readable one); the same fields and kept scenes
    pdm_closed: str = one_of("fast", ("fast", "reference"))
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
