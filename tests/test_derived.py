"""Inputs are never written to (issue 13 item 10): drift-train and drift-data prior keep the prior
and road files in a derived-data cache keyed by the scene cache's content hash, and a run that
fails its own checks writes nothing. Also what drift-train prints (item 12): one banner per stage,
no Lightning accelerator lines or advertisements."""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import stat
import subprocess
from pathlib import Path

import pytest

from drift.data.cache import SceneCache
from tests.conftest import in_process, train_command


def snapshot(root: Path) -> dict[str, str]:
    """Relative path → sha256 (and mode) of every file under ``root``: byte identity."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() + oct(p.stat().st_mode)
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _read_only_copy(cache: SceneCache, dest: Path) -> Path:
    shutil.copytree(cache.root, dest)
    for path in [dest, *dest.rglob("*")]:
        mode = path.stat().st_mode
        path.chmod(mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))  # chmod -R a-w
    return dest


def _writable(root: Path) -> None:
    for path in [root, *root.rglob("*")]:
        path.chmod(path.stat().st_mode | stat.S_IWUSR)


def test_derived_location_follows_the_environment(
    drt_cache: SceneCache, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from drift.data.derived import derived_dir, derived_root
    from drift.data.drivable import road_path
    from drift.data.prior.file import prior_path

    monkeypatch.setenv("DRIFT_DERIVED_CACHE", str(tmp_path / "mine"))
    assert derived_root() == tmp_path / "mine"
    monkeypatch.delenv("DRIFT_DERIVED_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert derived_root() == tmp_path / "xdg" / "drift" / "derived"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert derived_root() == tmp_path / "home" / ".cache" / "drift" / "derived"
    monkeypatch.setenv("DRIFT_DERIVED_CACHE", str(tmp_path / "mine"))
    where = tmp_path / "mine" / drt_cache.content_hash
    assert derived_dir(drt_cache.root) == where
    assert prior_path(drt_cache.root) == where / "prior.npz"
    assert road_path(drt_cache.root) == where / "road.npz"


def test_read_only_cache_trains_untouched_with_a_banner_per_stage(
    drt_cache: SceneCache, tmp_path: Path, derived_cache: Path
) -> None:
    """chmod -R a-w on a copy of a train cache: drift-train (drift planner: prior and road
    needed) exits 0, the cache is byte-identical afterwards and its derived files are in the
    derived cache. With progress on, the output is one banner per stage (real loss weights),
    no "Epoch 0" bars with v_num, no accelerator lines, no Lightning tips."""
    cache = _read_only_copy(drt_cache, tmp_path / "cache")
    before = snapshot(cache)
    command = [
        c for c in train_command(tmp_path / "run", cache, "train.stage2_epochs=2")
        if c != "--no-progress"
    ]  # fmt: skip
    env = {**os.environ, "DRIFT_DERIVED_CACHE": str(derived_cache), "COLUMNS": "120"}
    try:
        result = subprocess.run(command, capture_output=True, text=True, timeout=600, env=env)
        assert result.returncode == 0, result.stderr[-3000:]
        assert snapshot(cache) == before
    finally:
        _writable(cache)
    where = derived_cache / drt_cache.content_hash
    assert (where / "prior.npz").is_file() and (where / "road.npz").is_file()
    assert not (cache / "prior.npz").exists() and not (cache / "road.npz").exists()
    output = result.stdout + result.stderr
    lines = [line.strip() for line in re.split(r"[\r\n]", output) if line.strip()]
    assert "stage 1/2: proposal, 1 epoch (encoder frozen)" in lines, lines
    assert "stage 2/2: trajectory + 0.1 proposal + 0.2 road, 2 epochs" in lines, lines
    for noise in ("GPU available", "TPU available", "HPU available", "litlogger", "Tip:",
                  "v_num", "Epoch 0", "`Trainer.fit` stopped"):  # fmt: skip
        assert noise not in output, noise
    assert re.search(r"stage 2/2 epoch 2/2", output), output[-2000:]
    assert result.stdout.strip().splitlines()[-1].endswith("model.pt")  # stdout: the result only


def test_a_run_that_fails_its_checks_writes_nothing(
    drt_cache: SceneCache, tmp_path: Path, derived_cache: Path
) -> None:
    """30 scenes < train.batch_size=32: one line, exit 2, before any file is written (no run
    directory, nothing in the derived cache, the input cache unchanged)."""
    before = snapshot(drt_cache.root)
    run = tmp_path / "run"
    command = train_command(run, drt_cache.root, "train.batch_size=32")
    result = in_process(*command[2:])  # its main in this process; derived_cache set the env
    assert result.returncode == 2, result.stderr[-2000:]
    assert len(result.stderr.strip().splitlines()) == 1 and "batch_size" in result.stderr
    assert not run.exists() and not derived_cache.exists()
    assert snapshot(drt_cache.root) == before


def test_prior_cli_and_report_find_the_derived_prior(
    drt_cache: SceneCache, tmp_path: Path, derived_cache: Path, capsys: pytest.CaptureFixture
) -> None:
    """drift-data prior writes the prior into the derived cache (not the input cache); the
    report's Fig. 2 reader finds it there by the same function."""
    from drift.cli import run
    from drift.cli.data import main
    from drift.data.prior.file import prior_path
    from drift.experiments.report.build import prior_figure

    before = snapshot(drt_cache.root)
    assert run(main, ["prior", "--scenes", str(drt_cache.root), "--no-progress"]) == 0
    assert str(prior_path(drt_cache.root)) in capsys.readouterr().out
    assert prior_path(drt_cache.root).is_file() and snapshot(drt_cache.root) == before
    figure = Path(prior_figure(drt_cache.root, tmp_path / "fig2.png", scan=5))
    assert figure.read_bytes()[:4] == b"\x89PNG"
