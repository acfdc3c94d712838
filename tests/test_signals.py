"""SIGTERM / Ctrl-C to every command with worker processes (issue 13 item 3).

Each test starts the real console script with ``--workers 2`` (or ``--jobs 2``) in its own
session, waits until both workers are inside a job (tests/signal_site/sitecustomize.py makes the
job block, so the moment is exact and the test does not depend on how long real work takes),
sends a real signal to the parent and checks through /proc that every process it had started
(the workers and multiprocessing's resource tracker) is gone, that it printed one line and exited
128 + the signal number, and that it left no output behind (no summary.json, no prior.npz, no
manifest, no temp file). The shared mechanism: drift/data/workers.py.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from drift.data.cache import SceneCache
from drift.experiments.predict import predict_agent

ROOT = Path(__file__).resolve().parents[1]
HOOK = Path(__file__).resolve().parent / "signal_site"
pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")


def _stat(pid: int) -> list[str] | None:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None


def children(pid: int) -> list[int]:
    """Live child processes of ``pid`` (from /proc: psutil is not a dependency)."""
    kids = []
    for entry in os.listdir("/proc"):
        fields = _stat(int(entry)) if entry.isdigit() else None
        if fields and int(fields[1]) == pid and fields[0] != "Z":
            kids.append(int(entry))
    return kids


def descendants(pid: int) -> list[int]:
    found, todo = [], [pid]
    while todo:
        kids = children(todo.pop())
        found += kids
        todo += kids
    return found


def alive(pid: int) -> bool:
    fields = _stat(pid)
    return fields is not None and fields[0] != "Z"  # a zombie has exited


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def interrupt(
    tmp_path: Path,
    module: str,
    args: list[str],
    slow: str,
    workers: int = 2,
    signum: int = signal.SIGTERM,
    group: bool = False,
    sets: dict | None = None,
) -> str:
    """Run ``python -m module args``; once ``workers`` workers block in ``slow``, send ``signum``
    (to the process group with ``group``, as a terminal's Ctrl-C does). Asserts what every
    command must do; returns its stderr."""
    marks = tmp_path / "marks"
    marks.mkdir()
    hook = {"slow": slow, "marks": str(marks), "set": sets or {}}
    env = dict(os.environ, DRIFT_TEST_HOOK=json.dumps(hook),
               PYTHONPATH=os.pathsep.join([str(HOOK), str(ROOT)]))  # fmt: skip
    log = tmp_path / "stderr.txt"  # a file, not a pipe: an orphan holding a pipe would hang us
    with open(log, "wb") as handle:
        process = subprocess.Popen([sys.executable, "-m", module, *args], cwd=ROOT, env=env,
                                   stdout=subprocess.DEVNULL, stderr=handle,
                                   start_new_session=True)  # fmt: skip
    started: list[int] = []
    try:
        deadline = time.time() + 120
        while len(os.listdir(marks)) < workers and process.poll() is None:
            assert time.time() < deadline, "the workers never started their jobs"
            time.sleep(0.05)
        assert process.poll() is None, log.read_text()[-3000:]
        started = descendants(process.pid)
        assert any("resource_tracker" in cmdline(p) for p in started), started
        if group:
            os.killpg(process.pid, signum)
        else:
            process.send_signal(signum)
        process.wait(timeout=60)
        deadline = time.time() + 15
        while any(alive(p) for p in started) and time.time() < deadline:
            time.sleep(0.05)
        left = [f"{p}: {cmdline(p)}" for p in started if alive(p)]
        assert not left, f"processes outlived the stopped command: {left}"
        stderr = log.read_text()
        assert process.returncode == 128 + signum, stderr[-3000:]
        lines = stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("interrupted"), stderr[-3000:]
        assert "rerun the same command" in lines[0]
        return stderr
    finally:  # never leave a process behind, even when the test fails
        if process.poll() is None:
            process.kill()
        for pid in started:
            if alive(pid) and ("multiprocessing" in cmdline(pid)):
                os.kill(pid, signal.SIGKILL)


def no_temps(root: Path) -> None:
    assert not list(root.rglob(".*.tmp-*")) if root.exists() else True


@pytest.fixture(scope="module")
def cv_predictions(scored_cache: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("signals") / "cv.npz"
    predict_agent("constant_velocity", scored_cache, path, progress=False)
    return path


@pytest.mark.parametrize(
    "signum, group", [(signal.SIGTERM, False), (signal.SIGINT, True)], ids=["sigterm", "ctrl-c"]
)
def test_eval_workers_stop(
    signum: int, group: bool, scored_cache: Path, cv_predictions: Path, tmp_path: Path
) -> None:
    """drift-eval --workers 2: 12 scenes in two jobs, both blocked; nothing is written."""
    out = tmp_path / "scores"
    args = ["--scenes", str(scored_cache), "--predictions", str(cv_predictions), "--out",
            str(out), "--workers", "2", "--no-progress"]  # fmt: skip
    interrupt(tmp_path, "drift.cli.eval", args, "drift.scoring.evaluate:_score_tokens",
              signum=signum, group=group)  # fmt: skip
    assert not out.exists() or not [p for p in out.iterdir() if not p.name.startswith(".")]
    no_temps(out)


def test_prior_workers_stop(
    drt_cache: SceneCache, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """drift-data prior --workers 2 (30 scenes in three chunks of 12): no prior.npz, in the
    derived-data cache or anywhere else."""
    monkeypatch.setenv("DRIFT_DERIVED_CACHE", str(tmp_path / "derived"))
    args = ["prior", "--scenes", str(drt_cache.root), "--workers", "2", "--no-progress"]
    interrupt(tmp_path, "drift.cli.data", args, "drift.data.prior.build:_select_chunk",
              sets={"drift.data.prior.build:CHUNK_SCENES": 12})  # fmt: skip
    assert not list(tmp_path.rglob("prior.npz"))
    no_temps(tmp_path)


def test_build_workers_stop(tmp_path: Path) -> None:
    """drift-data build --workers 2 (two shards): no manifest; the rerun resumes (test_faults)."""
    from tests.test_faults import BUILD

    out = tmp_path / "cache"
    args = [*BUILD, "--out", str(out), "--workers", "2"]
    interrupt(tmp_path, "drift.cli.data", args, "drift.data.build:_run_job")
    assert not (out / "manifest.json").exists()
    no_temps(out)


def test_bench_scorer_pool_stops(tmp_path: Path) -> None:
    """drift-bench scorer --workers 2: its timing pool stops; no --json report."""
    report = tmp_path / "bench.json"
    golden = ROOT / "tests" / "data" / "golden" / "golden_v1.json"
    args = ["scorer", "--golden", str(golden), "--limit", "4", "--workers", "2", "--repeats",
            "1", "--reference-limit", "1", "--json", str(report)]  # fmt: skip
    interrupt(tmp_path, "drift.cli.bench", args, "drift.scoring.bench:_worker_run")
    assert not report.exists()


def test_ablate_cell_processes_stop(scored_cache: Path, tmp_path: Path) -> None:
    """drift-ablate --jobs 2 on two agent cells, both running: no cell summary, no report
    (6-11 s on 2 shared cores: both workers import torch)."""
    grid = tmp_path / "grid.yaml"
    grid.write_text(
        "name: pair\nkind: comparison\ncells:\n  - {name: cv, agent: constant_velocity}\n"
        "  - {name: human, agent: human}\n"
    )
    runs, reports = tmp_path / "runs", tmp_path / "reports"
    args = ["--grid", str(grid), "--profile", "smoke", "--train-scenes", str(scored_cache),
            "--test-scenes", str(scored_cache), "--runs", str(runs), "--reports", str(reports),
            "--jobs", "2", "--no-progress"]  # fmt: skip
    interrupt(tmp_path, "drift.cli.ablate", args, "drift.experiments.grid.ablate:run_task")
    assert not list(runs.rglob("summary.json"))
    assert not reports.exists() or not list(reports.iterdir())
