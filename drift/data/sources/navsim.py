"""Registers the real NAVSIM data (OpenScene logs, nuPlan maps, CAM_F0 JPEGs) as source `navsim`."""

from __future__ import annotations

from typing import Any

import numpy as np

from drift.data.map import MapLayers
from drift.data.scene import Scene
from drift.registry import SOURCES


@SOURCES.register("navsim")
class NavsimSource:
    """navsim.md §1–2; needs the `navsim` extra (pyogrio, pyproj) and the downloaded data."""

    name = "navsim"
    open_count = True  # the scene filter, not a count, decides the scenes (count 0: all)

    def plan(
        self, split: str, count: int, seed: int, image_width: int, config: dict[str, Any]
    ) -> list:
        from drift.data.navsim.source import plan

        return plan(split, count, seed, image_width, config)

    def build_shard(self, job: Any, keep: Any = None) -> tuple[list[Scene], np.ndarray, dict]:
        from drift.data.navsim.source import build_shard

        return build_shard(job, keep)

    def map_layers(self, name: str, config: dict[str, Any]) -> MapLayers:
        from drift.data.navsim.source import loaded_map

        return loaded_map(name)

    def after_build(self, split: str, config: dict[str, Any], built: set, failed: set) -> list:
        """Problems only the whole build can see: filter tokens that no log holds."""
        from drift.data.navsim.source import missing_filter_tokens

        missing = missing_filter_tokens(split, config, built, failed)
        return [
            {"kind": "token not in logs", "log": "", "token": t, "message": f"filter token {t} "
             "is in none of the logs read"}
            for t in missing
        ]  # fmt: skip
