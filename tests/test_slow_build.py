"""Full-size checks of the benchmark (minutes): run with `pytest -m slow`."""

from __future__ import annotations

from pathlib import Path

import pytest

from drift.config import load_config
from drift.data.cache import SceneCache
from drift.data.info import cache_stats
from drift.experiments.splits import ensure_splits


@pytest.mark.slow
def test_smoke_profile_splits_are_balanced_and_reproducible(tmp_path: Path) -> None:
    cfg = load_config("smoke")
    first = ensure_splits(cfg, tmp_path / "a", workers=2, progress=False)
    second = ensure_splits(cfg, tmp_path / "b", workers=2, progress=False)
    for split in first:
        assert SceneCache(first[split]).content_hash == SceneCache(second[split]).content_hash
    stats = cache_stats(SceneCache(first["test"]))
    # 100 curated scenes are too few for the ≥ 10 % per command of the cpu test split (checked
    # there with `drift-data info`); here: every command present, straight capped at 50 %
    assert all(stats["commands"][c] > 0 for c in ("left", "straight", "right")), stats["commands"]
    assert stats["commands"]["straight"] <= 0.5 * stats["count"]
    assert stats["speeds"].min() < 0.5 and stats["speeds"].max() > 12.0
