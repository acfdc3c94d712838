"""Registers the embedded SUMO benchmark as source `synth`."""

from __future__ import annotations

from typing import Any

import numpy as np

from drift.data.map import MapLayers
from drift.data.scene import Scene
from drift.registry import SOURCES


@SOURCES.register("synth")
class SynthSource:
    """SUMO traffic on the real city networks of the eclipse-sumo wheel (sumo.md)."""

    name = "synth"

    def plan(
        self, split: str, count: int, seed: int, image_width: int, config: dict[str, Any]
    ) -> list:
        from drift.data.synth.source import plan

        return plan(split, count, seed, image_width, config)

    def build_shard(self, job: Any, keep: Any = None) -> tuple[list[Scene], np.ndarray, dict]:
        from drift.data.synth.source import build_shard

        return build_shard(job, keep)

    def job_cost(self, job: Any) -> float:
        """A shard's relative cost, to start the costly ones first (drift/data/build.py)."""
        from drift.data.synth.source import job_cost

        return job_cost(job)

    def software(self) -> dict[str, str]:
        """What the scenes depend on beyond the config: SUMO's version. A log re-simulates bit
        for bit only under the SUMO that built it (closed_loop/provenance.py), and a resumed build
        under another SUMO would mix shards of two simulators (build.py refuses it)."""
        from drift.data.synth.simulate import sumo_version

        return {"sumo": sumo_version()}

    def map_layers(self, name: str, config: dict[str, Any]) -> MapLayers:
        """The network's layers as the build's ``config`` (SynthConfig fields) makes them."""
        from drift.data.synth.sim_inputs import baseline_spacing, network_index

        return network_index(name, baseline_spacing(config)).layers
