"""Full-size checks of the benchmark (minutes): run with `pytest -m slow`."""

from __future__ import annotations

from pathlib import Path

import pytest

from drift.config import load_config
from drift.data.build import ensure_splits
from drift.data.cache import SceneCache
from drift.data.info import cache_stats


@pytest.mark.slow
def test_smoke_profile_splits_are_balanced_and_reproducible(tmp_path: Path) -> None:
    cfg = load_config("smoke")
    first = ensure_splits(cfg, tmp_path / "a", workers=2, progress=False)
    second = ensure_splits(cfg, tmp_path / "b", workers=2, progress=False)
    for split in first:
        assert SceneCache(first[split]).content_hash == SceneCache(second[split]).content_hash
    stats = cache_stats(SceneCache(first["test"]))
    for command in ("left", "straight", "right"):
        assert stats["commands"][command] >= 0.10 * stats["count"], stats["commands"]
    assert stats["speeds"].min() < 0.5 and stats["speeds"].max() > 12.0
