"""Grids on SLURM (submitit; its LocalExecutor stands in for a cluster) and on Ray (a local Ray
instance): the same tables as local workers, byte for byte; the sbatch parameters and the
afterok graph; a killed job submitted again (issue 17)."""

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
from tests.test_ablate import TINY, ablate_command

GRID = (
    "name: exec\nkind: ablation\nreference: full\ncells:\n"
    "  - {name: full, label: Full}\n"
    "  - {name: mean48, label: Mean, from: full, inference: [model.aggregator.name=mean]}\n"
    "  - {name: no_road, label: w/o Road, train: [losses.road.enabled=false]}\n"
    "  - {name: cv, label: Constant velocity, agent: constant_velocity}\n"
)
SUBMITIT_LOCAL = ["--executor", "slurm", "--set=executor.slurm.cluster=local",
                  "--set=executor.slurm.cpus_per_task=1"]  # fmt: skip
RAY = ["--executor", "ray", "--set=executor.ray.num_cpus=1"]


def _grid(tmp_path: Path) -> Path:
    path = tmp_path / "exec.yaml"
    path.write_text(GRID)
    return path


def _run(root: Path, grid: Path, drt: SceneCache, test: Path, *extra: str) -> None:
    command = ablate_command(root, drt.root, test, *extra, grid=str(grid))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    result = subprocess.run(command, capture_output=True, text=True, timeout=900, env=env)
    assert result.returncode == 0, result.stderr[-3000:]


def _tables(root: Path) -> dict[str, bytes]:
    """The report's tables (md, tex, csv) and per-scene data; figures are drawn, not compared."""
    reports = root / "reports"
    return {p.name: p.read_bytes() for p in sorted(reports.iterdir())
            if p.suffix in (".md", ".tex", ".csv")}  # fmt: skip


def test_cell_dependencies_follow_training_and_stage1(tmp_path: Path, drt_cache: SceneCache):
    """Table IV's graph: Mean of 48 after Full (same model), w/o Road after Full (it adopts
    Full's stage 1), the decoder-free rows and agents after nothing."""
    from drift.executors.cells import cell_dependencies
    from drift.experiments.grid.ablate import plan_tasks
    from drift.experiments.grid.grid import load_grid

    tasks = plan_tasks(load_grid("component_table"), "smoke", [0, 1], [], tmp_path)
    deps = cell_dependencies(tasks, tmp_path, drt_cache.root)
    named = {(t.cell.name, t.seed): [(tasks[d].cell.name, tasks[d].seed) for d in deps[i]]
             for i, t in enumerate(tasks)}  # fmt: skip
    for seed in (0, 1):
        assert named[("full", seed)] == []
        assert named[("mean48", seed)] == [("full", seed)]
        assert named[("no_road", seed)] == [("full", seed)]
        assert named[("no_decoder", seed)] == []
        assert named[("no_decoder_road", seed)] == []


def test_sbatch_script_has_the_resources_and_dependency(tmp_path: Path):
    """What submitit would give sbatch on a cluster, from executor.slurm (paper defaults)."""
    from drift.config import load_config
    from drift.executors.slurm import sbatch_script

    cfg = load_config("paper", [
        "executor.slurm.partition=gpu", "executor.slurm.account=proj",
        "executor.slurm.additional=[--constraint=a100,--exclusive]",
    ])  # fmt: skip
    script = sbatch_script(cfg.executor.slurm, tmp_path / "%j", name="full-s0",
                           tasks_per_node=2, dependency=["101", "102"])  # fmt: skip
    for line in ("--partition=gpu", "--account=proj", "--gpus-per-node=1", "--cpus-per-task=16",
                 "--mem=64GB", "--time=1440", "--ntasks-per-node=2", "--nodes=1",
                 "--dependency=afterok:101:102", "--constraint=a100", "--job-name=full-s0",
                 "--signal=USR2@120"):  # fmt: skip
        assert f"#SBATCH {line}" in script, line
    assert "#SBATCH --exclusive\n" in script
    assert "srun" in script  # one srun task per DDP rank


def test_bad_sbatch_line_is_one_line(tmp_path: Path):
    from drift.config import load_config
    from drift.errors import ConfigError
    from drift.executors.slurm import sbatch_script

    cfg = load_config("smoke", ["executor.slurm.additional=[constraint=a100]"])
    with pytest.raises(ConfigError, match="not an sbatch option"):
        sbatch_script(cfg.executor.slurm, tmp_path, name="x")


def test_executor_is_not_hashed():
    """Where a cell runs is not what it computes: the same config hash and stage-1 key."""
    from drift.config import load_config
    from drift.experiments.runs import config_hash

    local = load_config("smoke")
    remote = load_config("smoke", ["executor.kind=slurm", "executor.slurm.gpus_per_node=4"])
    assert config_hash(local) == config_hash(remote)


@pytest.mark.slow  # three grids of two trainings each, ~3 min on 2 cores
def test_slurm_and_ray_write_the_same_tables_as_local(
    tmp_path: Path, drt_cache: SceneCache, scored_cache: Path
) -> None:
    grid = _grid(tmp_path)
    _run(tmp_path / "local", grid, drt_cache, scored_cache, "--jobs", "1")
    _run(tmp_path / "slurm", grid, drt_cache, scored_cache, *SUBMITIT_LOCAL,
         f"--set=executor.slurm.folder={tmp_path / 'sub'}")  # fmt: skip
    _run(tmp_path / "ray", grid, drt_cache, scored_cache, *RAY)
    local = _tables(tmp_path / "local")
    assert local and any(name.endswith(".md") for name in local)
    assert _tables(tmp_path / "slurm") == local
    assert _tables(tmp_path / "ray") == local
    experiment = tmp_path / "slurm" / "runs" / "exec-smoke"
    records = json.loads((experiment / "mean48" / "seed_0" / "jobs.json").read_text())
    full = json.loads((experiment / "full" / "seed_0" / "jobs.json").read_text())
    assert records[-1]["state"] == "done" and records[-1]["executor"] == "slurm"
    assert full[-1]["stdout"].startswith(str(experiment / "full" / "seed_0" / "slurm"))
    status = subprocess.run(
        [*ablate_command(tmp_path / "slurm", drt_cache.root, scored_cache, grid=str(grid)),
         "--status"], capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert status.returncode == 0, status.stderr
    assert "4 of 4 cells done" in status.stdout and "slurm job" in status.stdout


def _children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout
    return [int(p) for p in out.split()]


@pytest.mark.slow  # one grid of two trainings with a kill, ~1.5 min
def test_killed_slurm_job_is_submitted_again(
    tmp_path: Path, drt_cache: SceneCache, scored_cache: Path
) -> None:
    """SIGKILL the process of Full's job while it trains: the driver sees the job fail,
    cancels its dependants, submits it again (attempt 2) and the grid completes."""
    grid = _grid(tmp_path)
    command = ablate_command(tmp_path, drt_cache.root, scored_cache, *SUBMITIT_LOCAL,
                             "--set=train.stage2_epochs=4", grid=str(grid))  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    driver = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    records = tmp_path / "runs" / "exec-smoke" / "full" / "seed_0" / "jobs.json"
    deadline = time.time() + 300
    killed = None
    while killed is None and time.time() < deadline and driver.poll() is None:
        time.sleep(0.2)
        if not records.exists():
            continue
        controller = int(json.loads(records.read_text())[0]["job_id"])  # LocalJob: its pid
        workers = _children(controller)
        logs = list((records.parent.parent.parent / "_train").rglob("stage1/*"))
        if workers and logs:  # the cell's training has started
            os.kill(workers[0], signal.SIGKILL)
            killed = workers[0]
    assert killed is not None, "the job never started"
    out, err = driver.communicate(timeout=900)
    assert driver.returncode == 0, err.decode()[-3000:]
    history = json.loads(records.read_text())
    assert [r["state"] for r in history] == ["failed", "done"]
    assert [r["attempt"] for r in history] == [1, 2]
    assert "submitting it again" in err.decode()
    assert (tmp_path / "reports" / "exec-smoke.md").exists()
