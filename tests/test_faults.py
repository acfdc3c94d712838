"""Faults at the worst moment, through the real console scripts (issue 7 part 3).

Kills and a full disk are injected at a chosen write by tests/fault_child.py (kill -9 with half
a temp file on disk, or OSError(ENOSPC) after half the bytes), so every test is deterministic.

Covered elsewhere, not repeated here:
- kill -9 of a build between two shards (in-process builder): tests/test_scene_cache.py::
  test_killed_build_resumes_to_identical_content; a failed fsync leaves no shard: ::
  test_failed_write_leaves_no_partial_shard; content hash independent of the worker count: ::
  test_same_request_twice_gives_the_same_content_hash.
- kill -9 during a training stage, resumed to the weights of an uninterrupted run (default
  suite): tests/test_train.py::test_resume_after_kill.
- kill -9 during a grid cell (stage 2 of its second model), resumed to the same scores:
  tests/test_ablate.py::test_killed_grid_resumes_to_the_same_results; one drift-ablate with two
  worker processes trains no model twice: ::test_component_table_end_to_end.
- a sweep worker killed mid-trial: tests/test_sweep.py::test_killed_trial_fails_and_is_retried.
- SIGTERM / Ctrl-C to every command with worker processes: tests/test_signals.py.
"""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from drift.data.cache import SceneCache
from drift.experiments.predict import predict_agent
from tests.conftest import in_process

# pytest-xdist (pyproject.toml): the module on one worker, its reference eval once
pytestmark = pytest.mark.xdist_group("test_faults")

ROOT = Path(__file__).resolve().parents[1]
# the CLI request that equals conftest.build_tiny(out, **SMALL): small_cache's content hash
# (10 scenes in two shards: a fault in the second shard leaves the first one complete)
BUILD = [
    "build", "--split", "test", "--scenes", "10", "--profile", "smoke", "--no-progress",
    "--set", "data.curation.metric_cache=false", "--set", "data.synth.networks=[bs3d]",
    "--set", "data.synth.shard_size=5", "--set", "data.synth.sim_duration_s=120",
    "--set", "data.synth.warmup_s=30",
]  # fmt: skip


def cli(*args: str, timeout: int = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT
    )


def faulty(mode: str, name: str, *args: str) -> subprocess.CompletedProcess:
    """``python -m MODULE ARGS`` whose first atomic write of ``name`` is killed / disk-full."""
    return cli("tests.fault_child", mode, name, *args)


def temps(root: Path) -> list[Path]:
    return list(root.rglob(".*.tmp-*"))


def one_line_error(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr[-3000:]
    assert "Traceback" not in stderr
    return lines[0]


def assert_same_cache(out: Path, expected: SceneCache, stdout: str) -> None:
    assert f"content hash {expected.content_hash}" in stdout, stdout
    verify = in_process("drift.cli.data", "verify", str(out))
    assert verify.returncode == 0 and "all files match" in verify.stdout, verify.stderr
    assert not temps(out)


# ---- scene-cache builds ----------------------------------------------------------------------
def test_kill_mid_shard_write_then_rerun_gives_the_same_cache(
    tmp_path: Path, small_cache: Path
) -> None:
    """kill -9 while the second shard's images are half written: shard 0 is kept, shard 1 is
    not counted (no marker), the rerun removes the dead temp file and ends with the content
    hash of an uninterrupted build; drift-data verify is clean."""
    out = tmp_path / "cache"
    killed = faulty("kill", "shard_00001.images.npy", "drift.cli.data", *BUILD, "--out", str(out))
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    shards = out / "shards"
    assert (shards / "shard_00000.json").exists() and not (shards / "shard_00001.json").exists()
    left = temps(out)  # the half-written images of shard 1
    assert len(left) == 1 and left[0].name.startswith(".shard_00001.images.npy.tmp-"), left
    assert not (out / "manifest.json").exists()
    kept = (shards / "shard_00000.json").stat().st_mtime_ns
    rerun = in_process("drift.cli.data", *BUILD, "--out", str(out))
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    assert_same_cache(out, SceneCache(small_cache), rerun.stdout)
    assert (shards / "shard_00000.json").stat().st_mtime_ns == kept  # not rebuilt


def test_disk_full_during_a_shard_write(tmp_path: Path, small_cache: Path) -> None:
    """ENOSPC half way through shard 1's images: one line naming the file and 'disk full',
    exit 2, no partial shard (neither its scenes file, nor a marker, nor a temp file); with
    space again the rerun finishes to the uninterrupted content hash."""
    out = tmp_path / "cache"
    full = faulty("enospc", "shard_00001.images.npy", "drift.cli.data", *BUILD, "--out", str(out))
    assert full.returncode == 2, full.stderr[-2000:]
    line = one_line_error(full.stderr)
    assert str(out / "shards" / "shard_00001.images.npy") in line and "disk full" in line
    names = sorted(p.name for p in (out / "shards").iterdir())
    assert names == ["shard_00000.images.npy", "shard_00000.json", "shard_00000.scenes.npz"]
    assert not temps(out) and not (out / "manifest.json").exists()
    rerun = in_process("drift.cli.data", *BUILD, "--out", str(out))
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    assert_same_cache(out, SceneCache(small_cache), rerun.stdout)


# ---- scoring -----------------------------------------------------------------------------------
OUTPUTS = ("scores_pdms.csv", "scores_epdms.csv", "summary.json")


@pytest.fixture(scope="module")
def scored(scored_cache: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Two predictions files of the scored cache and an uninterrupted drift-eval of the first."""
    root = tmp_path_factory.mktemp("faults_eval")
    paths = {}
    for agent in ("constant_velocity", "human"):
        paths[agent] = root / f"{agent}.npz"
        predict_agent(agent, scored_cache, paths[agent], progress=False)
    reference = root / "reference"
    done = in_process(
        "drift.cli.eval", *_eval_args(scored_cache, paths["constant_velocity"], reference)
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return {"root": root, "predictions": paths, "reference": reference}


def _eval_args(scenes: Path, predictions: Path, out: Path) -> list[str]:
    return [
        "--scenes", str(scenes), "--predictions", str(predictions), "--out", str(out),
        "--no-progress",
    ]  # fmt: skip


@pytest.mark.parametrize("at", ["scores_pdms.csv", "summary.json"])
def test_killed_eval_leaves_no_partial_output_and_reruns_identically(
    at: str, scored: dict, scored_cache: Path, tmp_path: Path
) -> None:
    """kill -9 while drift-eval writes its first file (all scoring done) or its last one: no
    file at a final path is partial and there is no summary.json; the rerun's outputs are
    byte-identical to an uninterrupted run's and no temp file is left."""
    out = tmp_path / "scores"
    args = _eval_args(scored_cache, scored["predictions"]["constant_velocity"], out)
    killed = faulty("kill", at, "drift.cli.eval", *args)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    assert temps(out)  # killed mid-write: its half-written temp file is there
    assert not (out / "summary.json").exists()
    for name in OUTPUTS:  # what did reach a final path is complete
        if (out / name).exists():
            assert (out / name).read_bytes() == (scored["reference"] / name).read_bytes(), name
    rerun = in_process("drift.cli.eval", *args)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    for name in OUTPUTS:
        assert (out / name).read_bytes() == (scored["reference"] / name).read_bytes(), name
    assert not temps(out)


def test_killed_rescore_does_not_leave_the_old_summary(
    scored: dict, scored_cache: Path, tmp_path: Path
) -> None:
    """A finished output directory scored again with other predictions, killed between the two
    CSVs: the old summary.json is gone, so the new CSV never sits beside a summary of the old
    run (summary.json is the 'done' marker that drift-report and the grids read)."""
    out = tmp_path / "scores"
    human = _eval_args(scored_cache, scored["predictions"]["human"], out)
    assert in_process("drift.cli.eval", *human).returncode == 0
    old = {name: (out / name).read_bytes() for name in OUTPUTS}
    args = _eval_args(scored_cache, scored["predictions"]["constant_velocity"], out)
    killed = faulty("kill", "scores_epdms.csv", "drift.cli.eval", *args)
    assert killed.returncode == -signal.SIGKILL
    assert not (out / "summary.json").exists()
    assert (
        (out / "scores_pdms.csv").read_bytes()
        == (scored["reference"] / "scores_pdms.csv").read_bytes()
        != old["scores_pdms.csv"]
    )
    rerun = in_process("drift.cli.eval", *args)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    for name in OUTPUTS:
        assert (out / name).read_bytes() == (scored["reference"] / name).read_bytes(), name


# ---- grids: two drift-ablate processes on one --runs ---------------------------------------------
TRACE = """
import os, runpy, sys
import drift.experiments.grid.ablate as ablate
original = ablate.run_task
def traced(task, *args, **kwargs):
    with open({log!r}, "a") as handle:
        handle.write(f"{{task.cell.name}} {{task.seed}} {{os.getpid()}}\\n")
    return original(task, *args, **kwargs)
ablate.run_task = traced
sys.argv = ["drift-ablate", *sys.argv[1:]]
runpy.run_module("drift.cli.ablate", run_name="__main__", alter_sys=True)
"""


def test_two_ablate_processes_started_at_once_run_each_cell_once(
    tmp_path: Path, scored_cache: Path
) -> None:
    """Two drift-ablate processes on the same --runs, started together: every cell runs exactly
    once (its cell lock), between them both, and the report has every row."""
    grid = tmp_path / "grid.yaml"
    names = ["human", "pdm_closed", "cv", "human_b", "cv_b", "pdm_closed_b"]
    agents = ["human", "pdm_closed", "constant_velocity"] * 2
    cells = "".join(f"  - {{name: {n}, agent: {a}}}\n" for n, a in zip(names, agents, strict=True))
    grid.write_text(f"name: pair\nkind: comparison\ncells:\n{cells}")
    log = tmp_path / "cells.log"
    command = [
        sys.executable, "-c", TRACE.format(log=str(log)), "--grid", str(grid), "--profile",
        "smoke", "--train-scenes", str(scored_cache), "--test-scenes", str(scored_cache),
        "--runs", str(tmp_path / "runs"), "--reports", str(tmp_path / "reports"), "--jobs", "1",
        "--no-progress",
    ]  # fmt: skip
    processes = [
        subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        for _ in range(2)
    ]
    for process in processes:
        _, stderr = process.communicate(timeout=300)
        assert process.returncode == 0, stderr.decode()[-3000:]
    runs = [line.split() for line in log.read_text().splitlines()]
    assert sorted(r[0] for r in runs) == sorted(names)  # each cell once, none twice
    # (which process ran which cell depends on start-up timing; not asserted: it would flake)
    experiment = tmp_path / "runs" / "pair-smoke"
    for name in names:
        assert (experiment / name / "seed_0" / "summary.json").exists()
    report = (tmp_path / "reports" / "pair-smoke.md").read_text()
    assert "Not done yet" not in report


# ---- the atomic writer itself ---------------------------------------------------------------------
@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EDQUOT])
def test_full_disk_or_quota_keeps_the_existing_file(
    code: int, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A full disk (ENOSPC) or a full quota (EDQUOT) half way through rewriting a file: one
    line naming it, the earlier version intact, no temp file."""
    import builtins

    import drift.data.atomic as atomic
    from drift.errors import DriftError

    target = tmp_path / "summary.json"
    target.write_bytes(b"the earlier result\n")

    class Full:
        def __init__(self, handle) -> None:  # noqa: ANN001
            self.handle = handle

        def write(self, data: bytes) -> int:
            self.handle.write(data[: len(data) // 2])
            raise OSError(code, os.strerror(code))

        def __enter__(self) -> Full:
            return self

        def __exit__(self, *exc) -> None:  # noqa: ANN002
            self.handle.close()

    monkeypatch.setattr(atomic, "open", lambda *a, **k: Full(builtins.open(*a, **k)), raising=False)
    with pytest.raises(DriftError) as info:
        atomic.atomic_write_bytes(target, b"x" * 10_000)
    message = str(info.value)
    assert str(target) in message and "disk full" in message and "\n" not in message
    assert target.read_bytes() == b"the earlier result\n" and not temps(tmp_path)


def test_stale_temps_of_dead_writers_are_removed_live_ones_kept(tmp_path: Path) -> None:
    from drift.data.atomic import remove_stale_temps

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        names = [f".a.pkl.tmp-{dead.pid}", f".b.pkl.tmp-{live.pid}", f".c.pkl.tmp-{os.getpid()}",
                 "shard.pkl", ".hidden"]  # fmt: skip
        for name in names:
            (tmp_path / name).write_bytes(b"x")
        assert remove_stale_temps(tmp_path) == 1
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names[1:])
    finally:
        live.kill()
        live.wait()
