"""Shared fixtures: small real scene caches built with SUMO (a few seconds each).

The default command runs the suite in pytest-xdist worker processes (pyproject.toml addopts).
Each session fixture below is built once per run, not once per worker: the first worker to ask
builds it in the run's shared temp folder under a flock, the others wait and reuse it (read-only:
tests that damage a cache or a run copy it first). Each worker uses one torch thread, and the
processes it starts inherit OMP_NUM_THREADS=1, so that two workers do not fight over 2 cores.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from drift.config import load_config
from drift.data.build import build_cache
from drift.data.cache import SceneCache
from drift.experiments.splits import ANNOTATE_HOOK

DERIVED_ENV = "DRIFT_DERIVED_CACHE"  # drift/data/derived.py: where prior.npz / road.npz live
WORKER_ENV = "PYTEST_XDIST_WORKER"  # set by pytest-xdist in its workers (gw0, gw1, ...)


def pytest_configure(config: pytest.Config) -> None:
    """One intra-op thread per xdist worker, in it and in every process it starts."""
    if os.environ.get(WORKER_ENV):
        os.environ["OMP_NUM_THREADS"] = "1"
        os.environ["MKL_NUM_THREADS"] = "1"
        import torch

        torch.set_num_threads(1)


def shared_dir(
    tmp_path_factory: pytest.TempPathFactory, name: str, leaf: str, make: Callable[[Path], object]
) -> Path:
    """``<name>/<leaf>`` made by ``make(path)`` once per test run. Without xdist: in this
    session's temp folder. Under xdist: in the folder shared by this run's workers, the first
    worker building it under a flock while the others wait (a marker says it is complete)."""
    if not os.environ.get(WORKER_ENV):
        out = tmp_path_factory.mktemp(name) / leaf
        make(out)
        return out
    root = tmp_path_factory.getbasetemp().parent  # pytest-N/, above every worker's popen-gwX/
    out, done = root / name / leaf, root / f"{name}.done"
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if not done.exists():
            shutil.rmtree(root / name, ignore_errors=True)  # a worker that died mid-build
            make(out)
            done.touch()
    return out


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
    return SceneCache(shared_dir(tmp_path_factory, "cache", "test", build_tiny))


@pytest.fixture(scope="session")
def drt_cache(tmp_path_factory: pytest.TempPathFactory) -> SceneCache:
    """30 train-split scenes of Berlin (DRT): multi-lane roads, traffic lights."""

    def make(out: Path) -> None:
        build_tiny(
            out, split="train", count=30, networks=["DRT"], shard_size=30, sim_duration_s=150.0
        )

    return SceneCache(shared_dir(tmp_path_factory, "drt", "train", make))


SMALL = {"count": 10, "shard_size": 5}  # two shards of five scenes


@pytest.fixture(scope="session")
def small_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """10 test-split scenes of bs3d in two shards of 5 (tests/test_cache_safety.py and
    tests/test_cache_repair.py damage copies of it)."""
    return shared_dir(tmp_path_factory, "safety", "test", lambda out: build_tiny(out, **SMALL))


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

    def make(out: Path) -> None:
        build_cache(
            "synth", "test", 12, 0, out, 64, tiny_synth_config(shard_size=12), 1, False,
            ANNOTATE_HOOK, CURATION_OFF,
        )  # fmt: skip

    return shared_dir(tmp_path_factory, "eval", "test", make)


def in_process(module: str, *args: str) -> subprocess.CompletedProcess:
    """``python -m MODULE ARGS`` (a drift.cli module) through its main in this process: the
    exit code, stdout and stderr the console script gives, without a process start (Lightning's
    import alone is seconds). Tests about the process itself (signals, kills, imports) keep a
    real one."""
    import contextlib
    import importlib
    import io

    from drift.cli import run

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = run(importlib.import_module(module).main, list(args))
        except SystemExit as exc:  # argparse's errors and --help, as the interpreter ends them
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
            if isinstance(exc.code, str):
                print(exc.code, file=err)
    return subprocess.CompletedProcess(list(args), code, out.getvalue(), err.getvalue())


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

    def make(out: Path) -> None:
        result = subprocess.run(
            train_command(out, drt_cache.root), capture_output=True, text=True, timeout=600
        )
        assert result.returncode == 0, result.stderr[-3000:]

    return shared_dir(tmp_path_factory, "run", "run", make)
