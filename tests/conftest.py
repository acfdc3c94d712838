"""Shared fixtures: small real scene caches built with SUMO (a few seconds each)."""

from __future__ import annotations

from pathlib import Path

import pytest
from omegaconf import OmegaConf

from drift.config import load_config
from drift.data.build import build_cache
from drift.data.cache import SceneCache
from drift.experiments.splits import ANNOTATE_HOOK

DERIVED_ENV = "DRIFT_DERIVED_CACHE"  # drift/data/derived.py: where prior.npz / road.npz live


@pytest.fixture(scope="session", autouse=True)
def session_derived_cache(tmp_path_factory: pytest.TempPathFactory):  # noqa: ANN201
    """Every test (and every CLI it starts: subprocesses inherit the environment) keeps derived
    files (prior, road) in a temporary cache, never in ~/.cache of whoever runs the suite."""
    import os

    previous = os.environ.get(DERIVED_ENV)
    os.environ[DERIVED_ENV] = str(tmp_path_factory.mktemp("derived"))
    yield Path(os.environ[DERIVED_ENV])
    if previous is None:
        os.environ.pop(DERIVED_ENV, None)
    else:
        os.environ[DERIVED_ENV] = previous


@pytest.fixture
def derived_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A derived-data cache of this test alone (for tests that count what is computed)."""
    root = tmp_path / "derived"
    monkeypatch.setenv(DERIVED_ENV, str(root))
    return root


def tiny_synth_config(**changes) -> dict:
    """The smoke profile's synth config on one small network, shortened for tests."""
    cfg = load_config("smoke")
    synth = OmegaConf.to_container(cfg.data.synth, resolve=True)
    synth.update(
        {"networks": ["bs3d"], "shard_size": 10, "sim_duration_s": 120.0, "warmup_s": 30.0}
    )
    synth.update(changes)
    return synth


def build_tiny(
    out: Path, split: str = "test", count: int = 20, seed: int = 0, workers: int = 1, **changes
) -> dict:
    return build_cache(
        "synth", split, count, seed, out, 64, tiny_synth_config(**changes), workers, progress=False
    )


@pytest.fixture(scope="session")
def tiny_cache(tmp_path_factory: pytest.TempPathFactory) -> SceneCache:
    """20 test-split scenes of Braunschweig (bs3d), two shards."""
    out = tmp_path_factory.mktemp("cache") / "test"
    build_tiny(out)
    return SceneCache(out)


@pytest.fixture(scope="session")
def drt_cache(tmp_path_factory: pytest.TempPathFactory) -> SceneCache:
    """30 train-split scenes of Berlin (DRT): multi-lane roads, traffic lights."""
    out = tmp_path_factory.mktemp("cache") / "train"
    build_tiny(out, split="train", count=30, networks=["DRT"], shard_size=30, sim_duration_s=150.0)
    return SceneCache(out)


CURATION_OFF = {
    "metric_cache": True,
    "enabled": False,
    "drop_human_failures": True,
    "cv_max_pdms": 0.9,
    "splits": ["test"],
}


@pytest.fixture(scope="session")
def scored_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """12 test-split scenes of bs3d with the metric cache (PDM-Closed), uncurated."""
    out = tmp_path_factory.mktemp("eval") / "test"
    build_cache(
        "synth", "test", 12, 0, out, 64, tiny_synth_config(shard_size=12), 1, False,
        ANNOTATE_HOOK, CURATION_OFF,
    )  # fmt: skip
    return out


TINY_TRAIN = ["train.batch_size=8", "train.limit_train_batches=2", "train.log_every_n_steps=1"]


def train_command(out: Path, scenes: Path, *extra: str) -> list[str]:
    """drift-train --profile smoke at tiny size (2 batches per epoch) as a subprocess command."""
    import sys

    return [
        sys.executable, "-m", "drift.cli.train", "--profile", "smoke", "--scenes", str(scenes),
        "--out", str(out), "--no-progress", *[f"--set={o}" for o in [*TINY_TRAIN, *extra]],
    ]  # fmt: skip


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory: pytest.TempPathFactory, drt_cache: SceneCache) -> Path:
    """A smoke-profile run trained by drift-train in its own process on drt_cache (read-only:
    tests that damage a run copy it first)."""
    import subprocess

    out = tmp_path_factory.mktemp("run") / "run"
    result = subprocess.run(
        train_command(out, drt_cache.root), capture_output=True, text=True, timeout=600
    )
    assert result.returncode == 0, result.stderr[-3000:]
    return out
