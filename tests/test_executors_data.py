"""Data-parallel work on Ray and SLURM (issue 17 item 3): build shards, prior chunks and scoring
chunks as Ray tasks on one local Ray instance shared by the module, and scoring as a submitit
job array (its LocalExecutor stands in for a cluster), give the files of a local run: the same
content hash, the same prior arrays, the same score CSVs byte for byte. Each test also checks
that the work went through the engine (a spy on drift/executors/parallel.py's engine path), and
the Ray and SLURM runs cut the scenes into other chunks than the local one, so the results are
shown not to depend on chunking either."""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from drift.data.cache import SceneCache
from tests.conftest import DERIVED_ENV, in_process

# pytest-xdist (pyproject.toml): the module on one worker, so one Ray instance serves it
pytestmark = pytest.mark.xdist_group("test_executors_data")

TINY_BUILD = [
    "--profile", "smoke", "--split", "test", "--scenes", "10", "--no-progress",
    "--set", "data.synth.networks=[bs3d]",
    "--set", "data.synth.shard_size=5",  # two shards: two Ray tasks
    "--set", "data.synth.sim_duration_s=100",
    "--set", "data.synth.warmup_s=30",
]  # fmt: skip


@pytest.fixture(scope="module")
def ray_instance() -> Iterator[object]:
    """One local Ray instance (2 CPUs, started once: ~10 s) that every ``--executor ray`` in the
    module joins (drift/executors/ray_cluster.py reuses an open session and leaves it open)."""
    import ray

    from drift.executors.ray_cluster import PASSED_PREFIXES

    if ray.is_initialized():  # another module's, in this process: use it, leave it to its owner
        yield ray
        return
    env = {k: v for k, v in os.environ.items() if k.startswith(PASSED_PREFIXES)}
    ray.init(
        address="local", num_cpus=2, include_dashboard=False, logging_level=logging.WARNING,
        runtime_env={"env_vars": env},
    )  # fmt: skip
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def local_build(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny test split built locally by drift-data build: two shards of five scenes, with
    the metric cache and the curation of a test split (the scorer's hook runs in the shards)."""
    out = tmp_path_factory.mktemp("local") / "test"
    result = in_process("drift.cli.data", "build", "--out", str(out), *TINY_BUILD)
    assert result.returncode == 0, result.stderr
    return out


@pytest.fixture
def engine_calls(monkeypatch: pytest.MonkeyPatch) -> dict[str, list[int]]:
    """The item counts of every parallel_map that went to Ray or SLURM (the engine paths of
    drift/executors/parallel.py, wrapped)."""
    from drift.executors import parallel

    calls: dict[str, list[int]] = {"ray": [], "slurm": []}
    for kind in calls:
        original = getattr(parallel, f"_{kind}_map")

        def spy(fn, items, *rest, _kind=kind, _original=original):  # noqa: ANN001, ANN202
            calls[_kind].append(len(items))
            yield from _original(fn, items, *rest)

        monkeypatch.setattr(parallel, f"_{kind}_map", spy)
    return calls


def test_ray_build_has_the_local_content_hash(
    ray_instance: object, local_build: Path, engine_calls: dict, tmp_path: Path
) -> None:
    """drift-data build --executor ray: each shard a Ray task writing to the same storage; the
    cache verifies and its content hash is the local build's."""
    out = tmp_path / "test"
    result = in_process("drift.cli.data", "build", "--out", str(out), *TINY_BUILD, "--executor",
                        "ray")  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert engine_calls["ray"] == [2]  # both shards as Ray tasks
    local, remote = SceneCache(local_build), SceneCache(out)
    assert remote.content_hash == local.content_hash
    assert f"content hash {local.content_hash}" in result.stdout
    assert remote.verify() == []


def _predictions(cache: SceneCache, path: Path) -> Path:
    """The human's plans stretched or shrunk per scene (seeded): scores spread below 1."""
    from drift.data.predictions import save_predictions

    rng = np.random.default_rng(0)
    poses = np.stack([cache.scene(t).human_trajectory() for t in cache.tokens])
    poses = poses * rng.uniform(0.5, 1.6, size=(len(poses), 1, 1))
    save_predictions(path, cache.tokens, poses.astype(np.float32))
    return path


def _score_files(out: Path) -> dict[str, bytes]:
    return {name: (out / name).read_bytes()
            for name in ("scores_pdms.csv", "scores_epdms.csv", "summary.json")}  # fmt: skip


def _eval(cache: Path, predictions: Path, out: Path, *extra: str) -> dict[str, bytes]:
    result = in_process("drift.cli.eval", "--scenes", str(cache), "--predictions",
                        str(predictions), "--out", str(out), "--no-progress", *extra)  # fmt: skip
    assert result.returncode == 0, result.stderr
    return _score_files(out)


@pytest.fixture(scope="module")
def local_scores(local_build: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple:
    """drift-eval of the local build in this process: one job of every scene."""
    root = tmp_path_factory.mktemp("scores")
    predictions = _predictions(SceneCache(local_build), root / "preds.npz")
    return predictions, _eval(local_build, predictions, root / "local")


def test_ray_scoring_writes_the_local_csvs(
    ray_instance: object, local_build: Path, local_scores: tuple, engine_calls: dict,
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:  # fmt: skip
    """drift-eval --executor ray in jobs of 4 scenes (3 Ray tasks; locally 1 job): the same
    CSVs and summary.json, byte for byte."""
    from drift.scoring import evaluate

    predictions, local = local_scores
    monkeypatch.setattr(evaluate, "JOB_SCENES", 4)
    scores = _eval(local_build, predictions, tmp_path / "ray", "--executor", "ray")
    assert engine_calls["ray"] == [3]
    assert scores == local
    pdms = (tmp_path / "ray" / "scores_pdms.csv").read_text().splitlines()
    assert len({line.rsplit(",", 1)[1] for line in pdms[1:-1]}) > 1  # the scores differ


def test_ray_proposal_scores_are_the_local_ones(
    ray_instance: object, local_build: Path, engine_calls: dict, monkeypatch: pytest.MonkeyPatch
) -> None:
    """score_plans (drift-eval --proposals) as 3 Ray tasks of 4 scenes, finishing in any order:
    the arrays of one local job, scene for scene (EC pairs each plan with its predecessor's)."""
    from drift.executors.parallel import using
    from drift.scoring import evaluate
    from drift.scoring.proposals import score_plans
    from tests.test_proposal_diagnostics import fake_proposals

    tokens, poses, proposals, _ = fake_proposals(SceneCache(local_build))
    local = score_plans(local_build, tokens, poses, proposals, progress=False)
    monkeypatch.setattr(evaluate, "JOB_SCENES", 4)
    with using(_executor("ray")):
        remote = score_plans(local_build, tokens, poses, proposals, progress=False)
    assert engine_calls["ray"] == [-(-len(tokens) // 4)]
    assert sorted(remote) == sorted(local)
    for key, array in local.items():
        np.testing.assert_array_equal(remote[key], array, err_msg=key)


def _executor(kind: str) -> object:
    from drift.config import load_config

    return load_config("cpu", [f"executor.kind={kind}"]).executor


def test_slurm_local_scoring_writes_the_local_csvs(
    local_build: Path, local_scores: tuple, engine_calls: dict, tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:  # fmt: skip
    """drift-eval --executor slurm with submitit's LocalExecutor: a job array of 2 jobs (each a
    process of its own, pickles and logs under executor.slurm.folder), the local CSVs."""
    from drift.scoring import evaluate

    predictions, local = local_scores
    monkeypatch.setattr(evaluate, "JOB_SCENES", 5)
    folder = tmp_path / "slurm"
    scores = _eval(
        local_build, predictions, tmp_path / "slurm-scores", "--executor", "slurm",
        "--set", "executor.slurm.cluster=local", "--set", f"executor.slurm.folder={folder}",
        "--set", "executor.slurm.poll_s=0.2",
    )  # fmt: skip
    assert engine_calls["slurm"] == [2]
    assert scores == local
    results = list(folder.glob("drift-score-*/*/*_result.pkl"))
    assert len(results) == 2, sorted(p.name for p in folder.rglob("*"))


def _prior_arrays(scenes: Path) -> tuple[dict[str, np.ndarray], dict]:
    import json

    from drift.data.prior.file import prior_path

    with np.load(prior_path(scenes), allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files if k != "meta"}
        meta = json.loads(str(data["meta"]))
    return arrays, meta


def test_ray_prior_is_the_local_prior(
    ray_instance: object, local_build: Path, engine_calls: dict, tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:  # fmt: skip
    """drift-data prior --executor ray in chunks of 3 scenes (4 Ray tasks, each worker given
    the pool once by the initializer; locally one chunk): the same arrays, in a derived-data
    cache of its own (the driver writes the file, the tasks only read the scene cache)."""
    from drift.data.prior import build

    monkeypatch.setenv(DERIVED_ENV, str(tmp_path / "local-derived"))
    result = in_process("drift.cli.data", "prior", "--scenes", str(local_build), "--no-progress")
    assert result.returncode == 0, result.stderr
    local, local_meta = _prior_arrays(local_build)

    monkeypatch.setenv(DERIVED_ENV, str(tmp_path / "ray-derived"))
    monkeypatch.setattr(build, "CHUNK_SCENES", 3)
    result = in_process("drift.cli.data", "prior", "--scenes", str(local_build), "--no-progress",
                        "--executor", "ray")  # fmt: skip
    assert result.returncode == 0, result.stderr
    n = len(SceneCache(local_build))
    assert engine_calls["ray"] == [-(-n // 3)]
    remote, remote_meta = _prior_arrays(local_build)
    assert sorted(remote) == sorted(local)
    for key, array in local.items():
        np.testing.assert_array_equal(remote[key], array, err_msg=key)
    assert (local["count"] > 0).any()
    for key in ("scenes_hash", "pool_hash", "params"):
        assert remote_meta[key] == local_meta[key]


def test_executor_set_takes_executor_keys_only(tmp_path: Path) -> None:
    """drift-eval and drift-data prior have no config of their own: --set takes executor.*
    keys only, refused in one line otherwise."""
    result = in_process("drift.cli.data", "prior", "--scenes", str(tmp_path), "--set",
                        "train.batch_size=8")  # fmt: skip
    assert result.returncode == 2
    assert "executor.* settings only" in result.stderr and "Traceback" not in result.stderr


def test_cpu_executor_is_the_dataclass_default() -> None:
    """executor_from_args builds the cpu profile's executor.* without the whole config when
    nothing is asked (no torch import before a first mistake): it must be the default."""
    import argparse

    from omegaconf import OmegaConf

    from drift.cli import executor_from_args
    from drift.config import load_config
    from drift.executors.config import ExecutorConfig

    plain = executor_from_args(argparse.Namespace(executor=None, overrides=[]), only=True)
    assert plain == load_config("cpu").executor == OmegaConf.structured(ExecutorConfig())
    asked = executor_from_args(argparse.Namespace(executor="ray", overrides=[]), only=True)
    assert asked.kind == "ray"
