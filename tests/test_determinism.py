"""Determinism on CPU across processes (issue 7 part 5; docs/determinism.md).

Same seed → bit-identical weights, byte-identical predictions and scores, each step in a fresh
process. Within one process: tests/test_train.py::test_same_seed_same_weights_and_predictions
(two trainings, batch-size independent proposals); resumed training equals an uninterrupted
one: tests/test_train.py::test_resume_after_kill; scene caches: the content hash does not
depend on the worker count (tests/test_scene_cache.py::
test_same_request_twice_gives_the_same_content_hash, tests/test_eval.py::
test_curated_build_is_deterministic_across_worker_counts).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from drift.data.cache import SceneCache
from drift.data.predictions import load_predictions
from drift.experiments.predict import predict_checkpoint
from tests.conftest import train_command

ROOT = Path(__file__).resolve().parents[1]


def parallel(*commands: list[str]) -> None:
    """Run ``python -m`` commands at the same time, each in its own process; all must pass."""
    processes = [
        subprocess.Popen([sys.executable, "-m", *c], cwd=ROOT, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
        for c in commands
    ]  # fmt: skip
    for process in processes:
        _, stderr = process.communicate(timeout=600)
        assert process.returncode == 0, stderr[-3000:]


def test_predictions_and_scores_are_byte_identical_across_processes(
    tiny_run: Path, scored_cache: Path, tmp_path: Path
) -> None:
    """drift-predict --seed 3 in two processes: the same .npz bytes (a fixed zip timestamp);
    drift-eval in two processes: the same CSV and summary bytes; --seed 4 draws other
    proposals. (The two processes of each pair run at the same time.)"""
    predict = ["drift.cli.predict", "--checkpoint", str(tiny_run), "--scenes", str(scored_cache),
               "--seed", "3", "--no-progress", "--out"]  # fmt: skip
    parallel([*predict, str(tmp_path / "a.npz")], [*predict, str(tmp_path / "b.npz")])
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    predict_checkpoint(tiny_run, scored_cache, tmp_path / "c.npz", seed=4, progress=False)
    other, same = load_predictions(tmp_path / "c.npz"), load_predictions(tmp_path / "a.npz")
    assert not np.array_equal(other["proposals"], same["proposals"])
    assert np.array_equal(other["tokens"], same["tokens"])
    score = ["drift.cli.eval", "--scenes", str(scored_cache), "--predictions",
             str(tmp_path / "a.npz"), "--no-progress", "--out"]  # fmt: skip
    parallel([*score, str(tmp_path / "scores_a")], [*score, str(tmp_path / "scores_b")])
    outputs = [
        {p.name: p.read_bytes() for p in sorted((tmp_path / name).iterdir())}
        for name in ("scores_a", "scores_b")
    ]
    assert outputs[0] == outputs[1]
    assert set(outputs[0]) == {"scores_pdms.csv", "scores_epdms.csv", "summary.json"}


@pytest.mark.slow
def test_two_trainings_in_two_processes_give_identical_weights(
    tiny_run: Path, drt_cache: SceneCache, tmp_path: Path
) -> None:
    """A second drift-train from scratch in a fresh process, same seed and thread count:
    every tensor of the final weights equals the first run's (and the file's bytes too)."""
    again = tmp_path / "again"
    result = subprocess.run(train_command(again, drt_cache.root), capture_output=True,
                            text=True, timeout=600)  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    a = torch.load(tiny_run / "checkpoints" / "model.pt", weights_only=True)
    b = torch.load(again / "checkpoints" / "model.pt", weights_only=True)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("flag", [True, False])
def test_train_deterministic_flag_reaches_the_trainer(
    flag: bool, drt_cache: SceneCache, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """train.deterministic (default true) is accepted either way and handed to Lightning's
    Trainer(deterministic=...), which calls torch.use_deterministic_algorithms and sets
    CUBLAS_WORKSPACE_CONFIG=:4096:8 (docs/determinism.md)."""
    import drift.train.run as run_module
    from drift.config import load_config

    seen = {}

    class Stop(Exception):
        pass

    def trainer(**kwargs):  # noqa: ANN003, ANN202
        seen.update(kwargs)
        raise Stop

    monkeypatch.setattr(run_module.L, "Trainer", trainer)
    cfg = load_config("smoke", [f"train.deterministic={str(flag).lower()}"])
    assert load_config("smoke").train.deterministic is True
    with pytest.raises(Stop):
        run_module.train(cfg, tmp_path / "run", drt_cache.root, progress=False)
    assert seen["deterministic"] is flag
