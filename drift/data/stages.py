"""Seconds a scene-cache build spends in each of its stages, filled by the build itself.

Not a profiler: the build wraps each stage in :func:`stage` (two ``perf_counter`` calls), every
process keeps its own totals, and ``drift.data.build`` sends a worker's totals back with its
shard, so ``drift-bench build`` can print each stage's share. The stages do not nest; what a
build spends outside them (imports, process start, the progress bar) is no stage.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator

# setup: network indices and split regions (per process); simulate: duarouter + SUMO + recording;
# select: candidate windows and the balanced choice of runs; cut: Scene records; curate: the
# build-time hook (metric cache, curation); render: camera frames; write: maps and shards
STAGES = ("setup", "simulate", "select", "cut", "curate", "render", "write")

_seconds: dict[str, float] = dict.fromkeys(STAGES, 0.0)


@contextlib.contextmanager
def stage(name: str) -> Iterator[None]:
    """Add the time spent in the block to stage ``name`` of this process."""
    start = time.perf_counter()
    try:
        yield
    finally:
        _seconds[name] += time.perf_counter() - start


def take() -> dict[str, float]:
    """This process's seconds per stage since the last call; resets them."""
    out = dict(_seconds)
    for name in STAGES:
        _seconds[name] = 0.0
    return out


def add(total: dict[str, float], part: dict[str, float]) -> None:
    """Add ``part``'s seconds into ``total`` (stage by stage)."""
    for name, seconds in part.items():
        total[name] = total.get(name, 0.0) + seconds
