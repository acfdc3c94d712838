"""The `navsim` source: OpenScene logs + nuPlan maps + CAM_F0 JPEGs → the scene cache.

One shard per log (parallel over logs, resumable per log). Problems of one scene or one log
(a missing or corrupt JPEG, a log without annotations, an unknown map location, a truncated
pickle) are recorded per scene and counted in the manifest, never fatal (NAVSIM issue #159 is
the anti-example: one missing JPEG stops its whole run). Metric-cache fields (PDM-Closed, the
corrected route) are added by the build's annotation hook, as for the embedded benchmark.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from drift.data.map import MapLayers
from drift.data.navsim.formats import (
    DATA_SPLITS,
    LOGS_DIR,
    MAP_ALIASES,
    MAP_VERSION,
    SENSORS_DIR,
)
from drift.data.navsim.images import frame_size, read_jpeg
from drift.data.navsim.logs import load_filter, load_log, scene_windows
from drift.data.navsim.scenes import scene_from_window
from drift.data.scene import CURRENT_FRAME, NUM_HISTORY_FRAMES, Scene
from drift.errors import CacheError, DriftError


@dataclass(frozen=True)
class LogJob:
    """One log pickle to turn into one shard."""

    index: int
    split: str
    log_path: str
    image_width: int
    navsim: dict  # NavsimConfig fields, paths resolved
    count: int = 0  # scenes expected (unknown before the log is read)
    network: None = None  # maps are found per log (navsim.md §1.2 map_location)
    fallbacks: tuple = ()

    @property
    def log_name(self) -> str:
        return Path(self.log_path).stem


def _need(config: dict, key: str, hint: str) -> Path:
    value = config.get(key) or ""
    if not value:
        raise DriftError(f"data.navsim.{key} is not set; {hint}")
    path = Path(value).expanduser()
    if not path.is_dir():
        raise DriftError(f"data.navsim.{key}={value}: no such directory; {hint}")
    return path


def data_split(split: str, config: dict) -> str:
    """The OpenScene data split (``navsim_logs/<it>``) a split reads (navsim.md §1.7)."""
    mapping = {**DATA_SPLITS, **(config.get("data_splits") or {})}
    root = Path(config.get("openscene_root") or ".").expanduser()
    if split not in mapping and (root / LOGS_DIR / split).is_dir():
        return split  # a split exported under its own name (drift-data export-navsim)
    if split not in mapping:
        raise DriftError(
            f"split {split!r}: no OpenScene data split known for it; set "
            f"data.navsim.data_splits.{split}=trainval|test|mini (known: {', '.join(sorted(mapping))})"
        )
    return mapping[split]


def filter_path(split: str, config: dict) -> str:
    path = (config.get("filters") or {}).get(split)
    if not path:
        raise DriftError(
            f"split {split!r}: no scene filter; pass --filter PATH/{split}.yaml or set "
            f"data.navsim.filters.{split} (NAVSIM's train_test_split/scene_filter/{split}.yaml)"
        )
    return str(Path(path).expanduser())


def plan(split: str, count: int, seed: int, image_width: int, config: dict) -> list[LogJob]:
    """One job per log of ``navsim_logs/<data split>/`` that the filter's log_names admit."""
    root = _need(config, "openscene_root", "point it at OPENSCENE_DATA_ROOT (navsim_logs/ inside)")
    _need(config, "maps_root", "point it at NUPLAN_MAPS_ROOT (nuplan-maps-v1.0.json inside)")
    filt = load_filter(filter_path(split, config))
    logs_dir = root / LOGS_DIR / data_split(split, config)
    if not logs_dir.is_dir():
        raise DriftError(f"{logs_dir}: no such log directory (download the {split} logs)")
    logs = sorted(logs_dir.glob("*.pkl"))
    if filt.log_names is not None:
        wanted = set(filt.log_names)
        logs = [p for p in logs if p.stem in wanted]
    if not logs:
        raise DriftError(f"{logs_dir}: no log pickle of the filter's logs")
    resolved = dict(config, filters={split: filter_path(split, config)})
    return [
        LogJob(index=i, split=split, log_path=str(p), image_width=image_width, navsim=resolved)
        for i, p in enumerate(logs)
    ]


def map_location(name: str) -> str:
    return MAP_ALIASES.get(name, name)  # navsim.md §1.6


@lru_cache(maxsize=8)
def load_map(maps_root: str, location: str) -> MapLayers:
    """The MapLayers of a nuPlan location, from ``<maps_root>/<location>/<version>/map.gpkg``."""
    from drift.data.navsim.gpkg_reader import read_gpkg

    index = Path(maps_root) / f"{MAP_VERSION}.json"
    try:
        versions = json.loads(index.read_text())
    except FileNotFoundError:
        raise CacheError(f"{index}: missing map index (part of the nuPlan maps archive)") from None
    except ValueError as exc:
        raise CacheError(f"{index}: not JSON ({exc})") from None
    if location not in versions:
        raise CacheError(
            f"unknown map location {location!r}: not in {index} ({', '.join(sorted(versions))})"
        )
    version = str(versions[location]["version"])
    return read_gpkg(Path(maps_root) / location / version / "map.gpkg", location)


_LOADED: dict[str, MapLayers] = {}  # maps this process read, handed to the cache writer


def loaded_map(name: str) -> MapLayers:
    """A map this process read while building shards (the cache writer stores it)."""
    return _LOADED[name]


def build_shard(
    job: LogJob, keep: Callable[[Scene, MapLayers], bool] | None = None
) -> tuple[list[Scene], np.ndarray, dict]:
    """Scenes of one log, their CAM_F0 history frames and the shard's statistics."""
    cfg = job.navsim
    size = frame_size(
        job.image_width, int(cfg.get("image_height", 0)), int(cfg.get("crop_rows", 0))
    )
    crop = int(cfg.get("crop_rows", 0))
    empty = np.zeros((0, NUM_HISTORY_FRAMES, size[1], size[0], 3), dtype=np.uint8)
    stats: dict[str, Any] = {"candidates": 0, "kept": 0, "problems": []}

    def problem(kind: str, message: str, token: str = "") -> None:
        stats["problems"].append(
            {"kind": kind, "log": job.log_name, "token": token, "message": message}
        )

    try:
        frames = load_log(Path(job.log_path))
    except CacheError as exc:
        problem("log unreadable", str(exc))
        return [], empty, stats
    filt = load_filter(cfg["filters"][job.split])
    starts = scene_windows(frames, filt)
    stats["candidates"] = len(starts)
    if not starts:
        return [], empty, stats
    location = map_location(str(frames[starts[0] + CURRENT_FRAME]["map_location"]))
    try:
        layers = load_map(str(Path(cfg["maps_root"]).expanduser()), location)
    except CacheError as exc:
        kind = "unknown map location" if "unknown map location" in str(exc) else "map unreadable"
        for s in starts:
            problem(kind, str(exc), str(frames[s + CURRENT_FRAME]["token"]))
        return [], empty, stats
    _LOADED[location] = layers
    sensors = Path(cfg["openscene_root"]).expanduser() / SENSORS_DIR
    sensors = Path(cfg.get("sensor_root") or sensors) / data_split(job.split, cfg)
    scenes, images = [], []
    built: set[int] = set()
    for start in starts:
        window = frames[start : start + filt.num_frames]
        token = str(window[CURRENT_FRAME]["token"])
        # the predecessor is the scene one frame earlier, when it is in this cache (EC, §4.5)
        predecessor = str(frames[start + CURRENT_FRAME - 1]["token"]) if start - 1 in built else ""
        where = f"{job.log_path} scene {token}"
        try:
            scene = scene_from_window(window, job.split, layers, predecessor, where)
            frames_rgb = np.stack(
                [
                    read_jpeg(sensors / f["cams"]["CAM_F0"]["data_path"], size, crop)
                    for f in window[:NUM_HISTORY_FRAMES]
                ]
            )
        except CacheError as exc:
            kind = "missing annotations" if "annotations" in str(exc) else "scene unreadable"
            kind = "camera JPEG" if "JPEG" in str(exc) else kind
            problem(kind, str(exc), token)
            continue
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            problem("malformed frame", f"{where}: {type(exc).__name__}: {exc}", token)
            continue
        if keep is not None and not keep(scene, layers):
            continue
        scenes.append(scene)
        images.append(frames_rgb)
        built.add(start)
    stats["kept"] = len(scenes)
    return scenes, (np.stack(images) if images else empty), stats


def missing_filter_tokens(split: str, config: dict, built: set[str], failed: set[str]) -> list[str]:
    """Tokens the filter names that no log yields (neither built nor reported failing)."""
    filt = load_filter(filter_path(split, config))
    if filt.tokens is None:
        return []
    return sorted(filt.tokens - built - failed)
