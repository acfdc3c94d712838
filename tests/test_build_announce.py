"""A command that must build a split first says what it builds, where, and about how long."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

from drift.experiments.splits import announce_build


def test_announce_names_split_size_place_and_estimate(tmp_path: Path) -> None:
    spec = SimpleNamespace(split="train", scenes=10_000, seed=0)
    line = announce_build(spec, tmp_path / "train", curated=False, workers=2, source="synth")
    assert "train split" in line and "10,000 synth scenes" in line and "seed 0" in line
    assert str(tmp_path / "train") in line and "about 52 min" in line
    curated = announce_build(spec, tmp_path / "test", curated=True, workers=2, source="synth")
    assert "curated" in curated and "about 100 min" in curated


def test_announce_says_resume_when_a_build_was_interrupted(tmp_path: Path) -> None:
    (tmp_path / "build.json").write_text("{}")
    spec = SimpleNamespace(split="val", scenes=20, seed=1)
    line = announce_build(spec, tmp_path, curated=True, workers=1, source="synth")
    assert "resuming an interrupted build" in line and "under a minute" in line
