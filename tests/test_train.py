"""Training end to end at tiny sizes: overfit, determinism, resume after a kill, NaN stop,
ddp_spawn on 2 CPU processes, and the smoke train → predict → eval path through the CLIs."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from drift.config import load_config
from drift.data.cache import SceneCache
from drift.data.predictions import load_predictions
from drift.model.pca import TrajectoryPCA, expert_positions
from drift.train.data import SceneDataset, collate
from drift.train.module import NonFiniteLossError, PlannerModule
from tests.conftest import in_process, train_command

TINY = ["train.batch_size=8", "train.log_every_n_steps=1"]
MODEL = "checkpoints/model.pt"


def test_tiny_batch_overfits(drt_cache: SceneCache) -> None:
    """Stage 2 on 8 scenes: the final plan's ADE to the expert falls far below its start
    (after 70 steps about 0.08 of the start, measured with one torch thread; 0.03 after 100)."""
    torch.manual_seed(0)
    cfg = load_config("smoke")
    pca = TrajectoryPCA.fit(expert_positions(drt_cache))
    dataset = SceneDataset(drt_cache.root, pca, with_prior=True, with_road=True, progress=False)
    batch = collate([dataset[i] for i in range(8)])
    module = PlannerModule(cfg, pca, stage=2)
    optimizer = torch.optim.AdamW(module.model.parameters(), lr=3e-3)
    ades = []
    for _ in range(70):
        outputs = module.model(batch, module.training_alpha(8))
        total = sum(
            weight * module.losses[name](outputs, batch)[0]
            for name, weight in module.weights.items()
        )
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        error = (outputs["trajectory"][..., :2] - batch["expert"][..., :2]).norm(dim=-1).mean()
        ades.append(float(error.detach()))
    assert ades[-1] < 0.25 * ades[0], ades[::10]


def _train(out: Path, scenes: Path, *extra: str) -> subprocess.CompletedProcess:
    """drift-train through its main in this process (tests/conftest.py in_process)."""
    return in_process(
        "drift.cli.train", "--profile", "smoke", "--scenes", str(scenes), "--out", str(out),
        "--no-progress", *[f"--set={o}" for o in TINY + list(extra)],
    )  # fmt: skip


def test_same_seed_same_weights_and_predictions(drt_cache: SceneCache, tmp_path: Path) -> None:
    from drift.experiments.predict import predict_checkpoint
    from drift.train.run import train

    cfg = load_config("smoke", [*TINY, "train.limit_train_batches=2"])
    runs = [tmp_path / "a", tmp_path / "b"]
    for run in runs:
        train(cfg, run, drt_cache.root, progress=False)
    a, b = (torch.load(r / "checkpoints" / "model.pt", weights_only=True) for r in runs)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    for run in runs:
        predict_checkpoint(run, drt_cache.root, run / "p0.npz", seed=0, progress=False)
    p_a, p_b = (load_predictions(r / "p0.npz") for r in runs)
    assert np.array_equal(p_a["poses"], p_b["poses"])
    assert p_a["proposals"].shape == (len(drt_cache), 48, 8, 2)  # paper: 32 + 16 proposals
    assert list(p_a["proposal_alpha"]) == [0.5] * 32 + [0.9] * 16
    predict_checkpoint(runs[0], drt_cache.root, tmp_path / "p1.npz", seed=1, progress=False)
    assert not np.array_equal(load_predictions(tmp_path / "p1.npz")["proposals"], p_a["proposals"])
    # a scene's proposals do not depend on the batch it is predicted in
    again = tmp_path / "p0_again.npz"
    predict_checkpoint(
        runs[0], drt_cache.root, again, seed=0, overrides=["train.predict_batch_size=7"],
        progress=False,
    )  # fmt: skip
    assert np.allclose(load_predictions(again)["proposals"], p_a["proposals"], atol=1e-5)


def test_resume_after_kill(drt_cache: SceneCache, tmp_path: Path) -> None:
    """SIGKILL of a drift-train process during stage 1 once its first epoch is saved; the same
    command rerun (through its main, in this process) resumes from it and ends with the weights
    of an uninterrupted run (also in this process: the same thread count as the rerun)."""
    out = tmp_path / "run"
    overrides = [*TINY, "train.limit_train_batches=2", "train.stage1_epochs=6",
                 "train.stage2_epochs=1"]  # fmt: skip
    args = [
        "--profile", "smoke", "--scenes", str(drt_cache.root), "--out", str(out),
        "--no-progress", *[f"--set={o}" for o in overrides],
    ]  # fmt: skip
    command = [sys.executable, "-m", "drift.cli.train", *args]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    last = out / "checkpoints" / "stage1" / "last.ckpt"
    deadline = time.time() + 300
    while not last.exists() and time.time() < deadline and process.poll() is None:
        time.sleep(0.02)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert last.exists() and not (out / "checkpoints" / "stage1" / "done").exists()
    saved_epoch = torch.load(last, weights_only=False, map_location="cpu")["epoch"]
    resumed = in_process("drift.cli.train", *args)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert (out / "checkpoints" / "model.pt").exists()
    resumed_log = out / "logs" / "stage1-resume1" / "metrics.csv"
    first_epoch = int(resumed_log.read_text().splitlines()[1].split(",")[0])
    assert first_epoch >= saved_epoch  # not restarted from epoch 0
    merged = (out / "metrics.csv").read_text()
    assert merged.count("\n1,0,") >= 1  # the first attempt's epoch 0 is kept, not overwritten
    # the resumed run ends with the weights of an uninterrupted one (epoch-seeded order and RNG)
    through = tmp_path / "through"
    args[args.index(str(out))] = str(through)
    assert in_process("drift.cli.train", *args).returncode == 0
    a = torch.load(out / "checkpoints" / "model.pt", weights_only=True)
    b = torch.load(through / "checkpoints" / "model.pt", weights_only=True)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_nan_loss_stops_and_keeps_last_good_checkpoint(
    drt_cache: SceneCache, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from components.losses.trajectory import ArcLengthL1Loss
    from drift.train.run import train

    original = ArcLengthL1Loss.__call__
    calls = {"n": 0}

    def poisoned(self, outputs, batch):  # noqa: ANN001, ANN202
        calls["n"] += 1
        value, logs = original(self, outputs, batch)
        return (value * float("nan") if calls["n"] > 4 else value), logs

    monkeypatch.setattr(ArcLengthL1Loss, "__call__", poisoned)
    cfg = load_config("smoke", [*TINY, "model.planner=ego_mlp", "train.stage2_epochs=3"])
    with pytest.raises(NonFiniteLossError, match="non-finite train loss in stage 2 at epoch 1"):
        train(cfg, tmp_path / "run", drt_cache.root, progress=False)
    assert (tmp_path / "run" / "checkpoints" / "stage2" / "last.ckpt").exists()  # epoch 0
    assert not (tmp_path / "run" / "checkpoints" / "model.pt").exists()


@pytest.mark.slow  # ~30 s, two spawned processes
def test_ddp_spawn_two_processes_matches_one(drt_cache: SceneCache, tmp_path: Path) -> None:
    """ddp_spawn with 2 CPU processes × batch 4 against 1 process × batch 8, same scene order.

    A huge γ makes the arc-length weights uniform, so the per-process batches see the same
    objective; the fit to the expert must agree. (Weights are not compared element by element:
    L1's sign gradients cancel exactly on ties, last-ulp differences of a per-process mean break
    them, and Adam turns any non-zero gradient into a full ±lr first step.)
    """
    from drift.experiments.predict import predict_checkpoint
    from drift.train.run import train

    common = [
        "model.planner=ego_mlp", "train.shuffle=false", "train.stage2_epochs=4",
        "losses.trajectory.gamma=1e9", "train.lr=3e-3",
    ]  # fmt: skip
    configs = {
        "single": [*common, "train.batch_size=8", "train.strategy=ddp_spawn", "train.devices=1",
                   "train.accelerator=cpu"],
        "double": [*common, "train.batch_size=4", "train.strategy=ddp_spawn", "train.devices=2",
                   "train.accelerator=cpu"],
        "init": [*common, "train.batch_size=8", "train.lr=0"],
    }  # fmt: skip
    expert = np.stack([s.human_trajectory() for s in drt_cache])
    error = {}
    for name, overrides in configs.items():
        train(load_config("smoke", overrides), tmp_path / name, drt_cache.root, progress=False)
        out = tmp_path / f"{name}.npz"
        predict_checkpoint(tmp_path / name, drt_cache.root, out, progress=False)
        error[name] = float(np.abs(load_predictions(out)["poses"] - expert).mean())
    gained = error["init"] - error["single"]
    assert gained > 0.1 * error["init"], error
    assert abs(error["double"] - error["single"]) < 0.01 * gained, error


def test_smoke_train_predict_eval_cli(
    tiny_run: Path, drt_cache: SceneCache, scored_cache: Path, tmp_path: Path
) -> None:
    """The CI path: drift-train --profile smoke → drift-predict --checkpoint → drift-eval. The
    training is tiny_run's (drift-train in its own process, tests/conftest.py; copied, as the
    refused rerun below is pointed at it); predict and eval run through their mains here
    (tests/test_determinism.py runs both as processes). How long the path takes is measured by
    .ci/run's drift-ablate and drift-bench, not asserted here."""
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    for name in ("config.yaml", "env.json", "pca.npz", "metrics.csv", "checkpoints/model.pt"):
        assert (run / name).exists(), name
    env = json.loads((run / "env.json").read_text())
    assert env["packages"]["torch"] and env["threads"] >= 1
    header = (run / "metrics.csv").read_text().splitlines()[0]
    assert "train/drift/raw_cond_tau0.02_epoch" in header and "train/road/loss_epoch" in header
    predictions = run / "predictions" / "test.npz"
    predicted = in_process(
        "drift.cli.predict", "--checkpoint", str(run), "--scenes", str(scored_cache),
        "--out", str(predictions), "--no-progress",
    )  # fmt: skip
    assert predicted.returncode == 0, predicted.stderr[-2000:]
    scored = in_process(
        "drift.cli.eval", "--scenes", str(scored_cache), "--predictions", str(predictions),
        "--out", str(run / "scores"), "--no-progress",
    )  # fmt: skip
    assert scored.returncode == 0, scored.stderr[-2000:]
    summary = json.loads((run / "scores" / "summary.json").read_text())
    assert summary["pdms"]["scenes"] == len(SceneCache(scored_cache))
    before = (run / "config.yaml").read_bytes()
    # tiny_run's command with another learning rate, on the same run directory
    refused = in_process(*train_command(run, drt_cache.root, "train.lr=0.5")[2:])
    assert refused.returncode == 2 and "different config" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1
    assert (run / "config.yaml").read_bytes() == before


def test_bad_component_fails_before_the_run_dir_is_made(
    drt_cache: SceneCache, tmp_path: Path
) -> None:
    run = tmp_path / "run"
    failed = _train(run, drt_cache.root, "model.encoder.name=vjepa2")  # no weights
    assert failed.returncode == 2 and len(failed.stderr.strip().splitlines()) == 1
    assert "vjepa2" in failed.stderr and not run.exists()


def test_generator_none_trains_stage2_only(drt_cache: SceneCache, tmp_path: Path) -> None:
    """w/o Decoder (paper Table IV): no drift loss, so no stage 1; stage 2 trains the head."""
    from drift.train.run import stages, train

    cfg = load_config("smoke", [*TINY, "train.limit_train_batches=2", "model.generator.name=none"])
    assert stages(cfg) == [(2, int(cfg.train.stage2_epochs))]
    train(cfg, tmp_path / "run", drt_cache.root, progress=False)
    assert (tmp_path / "run" / "checkpoints" / "model.pt").exists()
    assert not (tmp_path / "run" / "checkpoints" / "stage1").exists()


def test_sigterm_exits_143_with_one_line_then_the_same_command_resumes(
    drt_cache: SceneCache, tmp_path: Path
) -> None:
    """A real SIGTERM to drift-train in stage 1, once an epoch is saved: exit 143 (128 + 15),
    one line naming stage and epoch, no final model; the same config then resumes to the end
    (rerun in-process: the command's config, the subprocess start is the slow part)."""
    from tests.conftest import TINY_TRAIN, train_command

    out = tmp_path / "run"
    extra = ["train.stage1_epochs=3", "train.stage2_epochs=1", "train.limit_train_batches=1"]
    process = subprocess.Popen(
        train_command(out, drt_cache.root, *extra),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    last = out / "checkpoints" / "stage1" / "last.ckpt"
    deadline = time.time() + 300
    while not last.exists() and time.time() < deadline and process.poll() is None:
        time.sleep(0.02)
    process.send_signal(signal.SIGTERM)
    stdout, stderr = process.communicate(timeout=300)
    assert process.returncode == 128 + signal.SIGTERM, (process.returncode, stderr[-2000:])
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr[-2000:]
    assert re.fullmatch(
        r"interrupted at stage 1/2 epoch [1-3]/3 \(finished epochs are saved\); "
        r"rerun the same command to resume",
        lines[0],
    ), lines
    assert not (out / "checkpoints" / "model.pt").exists() and "trained" not in stdout
    from drift.train.run import train

    train(load_config("smoke", [*TINY_TRAIN, *extra]), out, drt_cache.root, progress=False)
    assert (out / "checkpoints" / "model.pt").exists()
    assert (out / "logs" / "stage1-resume1" / "metrics.csv").exists()  # resumed, not restarted


def test_interrupt_names_the_stage_and_the_signal(
    drt_cache: SceneCache, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Ctrl-C inside Lightning's fit (Lightning turns it into sys.exit(1)) and before it (while
    the datasets are made) both end as TrainingInterrupted: exit code 130, one line."""
    import drift.train.run as run_module
    from drift.train.run import TrainingInterrupted, train

    cfg = load_config("smoke", [*TINY, "model.planner=ego_mlp", "train.limit_train_batches=1"])

    def ctrl_c(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        raise KeyboardInterrupt

    from drift.train.module import PlannerModule as Module

    monkeypatch.setattr(Module, "training_step", ctrl_c)
    with pytest.raises(TrainingInterrupted) as info:
        train(cfg, tmp_path / "fit", drt_cache.root, progress=False)
    assert info.value.exit_code == 130 and str(info.value).startswith(
        "interrupted at stage 1/1 epoch 1/"
    )
    monkeypatch.setattr(run_module, "SceneDataset", ctrl_c)
    with pytest.raises(TrainingInterrupted, match="before stage 1") as info:
        train(cfg, tmp_path / "data", drt_cache.root, progress=False)
    assert info.value.exit_code == 130 and "\n" not in str(info.value)

    # an ignored Ctrl-C stays ignored (a grid worker's: its parent stops it), SIGTERM is ours
    def check_handlers(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        assert signal.getsignal(signal.SIGTERM) not in (signal.SIG_DFL, signal.SIG_IGN)
        raise KeyboardInterrupt

    monkeypatch.setattr(run_module, "SceneDataset", check_handlers)
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with pytest.raises(TrainingInterrupted, match="before stage 1"):
            train(cfg, tmp_path / "ignored", drt_cache.root, progress=False)
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)


def test_resume_on_other_data_is_refused(
    drt_cache: SceneCache, tiny_cache: SceneCache, tmp_path: Path
) -> None:
    """data.json records the train and val caches (path, content hash); a rerun in the same
    run directory on other train or val data is refused in one line and changes nothing. The
    same content at another path (a moved or copied cache) resumes."""
    from drift.errors import DriftError
    from drift.train.run import train

    cfg = load_config("smoke", [*TINY, "model.planner=ego_mlp", "train.limit_train_batches=1"])
    out = tmp_path / "run"
    train(cfg, out, drt_cache.root, progress=False)
    data = json.loads((out / "data.json").read_text())
    assert data["train"] == {
        "path": str(drt_cache.root.resolve()), "content_hash": drt_cache.content_hash,
        "split": drt_cache.split, "scenes": len(drt_cache),
    }  # fmt: skip
    assert data["val"] is None
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    for scenes, val in ((tiny_cache.root, None), (drt_cache.root, tiny_cache.root)):
        with pytest.raises(DriftError, match="other data") as info:
            train(cfg, out, scenes, val, progress=False)
        assert "\n" not in str(info.value) and tiny_cache.content_hash[:12] in str(info.value)
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    moved = tmp_path / "moved"
    shutil.copytree(drt_cache.root, moved)
    train(cfg, out, moved, progress=False)
    assert (out / "checkpoints" / "model.pt").read_bytes() == before[out / MODEL]


def test_grid_never_reuses_a_model_trained_on_other_data(
    drt_cache: SceneCache, tiny_cache: SceneCache, tmp_path: Path
) -> None:
    """The grid's shared training runs are keyed by the train cache's content hash too: the
    same config on other data trains its own run and never adopts a stage 1 from other data."""
    from drift.experiments.runs import (
        Splits,
        ensure_trained,
        stage1_key,
        stage1_siblings,
        train_run_dir,
    )

    cfg = load_config("smoke", [*TINY, "model.planner=ego_mlp", "train.limit_train_batches=1"])
    other = load_config(
        "smoke", [*TINY, "model.planner=ego_mlp", "train.limit_train_batches=1",
                  "losses.road.enabled=false"],
    )  # fmt: skip
    a = ensure_trained(cfg, tmp_path, Splits(drt_cache.root, None, None), progress=False)
    b = ensure_trained(cfg, tmp_path, Splits(tiny_cache.root, None, None), progress=False)
    assert a != b and a == train_run_dir(tmp_path, cfg, drt_cache.root)
    for run, cache in ((a, drt_cache), (b, tiny_cache)):
        assert json.loads((run / "data.json").read_text())["train"]["content_hash"] == (
            cache.content_hash
        )
    assert stage1_key(cfg, drt_cache.root) != stage1_key(cfg, tiny_cache.root)
    assert stage1_key(other, drt_cache.root) == stage1_key(cfg, drt_cache.root)
    assert stage1_siblings(tmp_path, other, drt_cache.root) == [a]
    assert stage1_siblings(tmp_path, other, tiny_cache.root) == [b]
