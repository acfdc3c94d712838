"""Grids on SLURM (submitit; its LocalExecutor stands in for a cluster) and on Ray (a local Ray
instance): the same tables as local workers, byte for byte; the sbatch parameters and the
afterok graph; a killed job submitted again (issue 17)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from drift.data.cache import SceneCache
from tests.conftest import in_process
from tests.test_ablate import ablate_command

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


def _run(root: Path, grid: Path | str, drt: SceneCache, test: Path, *extra: str) -> None:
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


FAKE_SLURM = {  # a cluster's commands as far as submitit uses them: submit, query, cancel
    "sbatch": 'n=$(( $(cat "$FAKE_SLURM/counter" 2>/dev/null || echo 100) + 1 ))\n'
    'echo $n > "$FAKE_SLURM/counter"\ncp "${@: -1}" "$FAKE_SLURM/job_$n.sh"\n'
    'echo "Submitted batch job $n"\n',
    "sacct": 'echo "JobID|State|NodeList"\nwhile [ $# -gt 0 ]; do\n'
    '  if [ "$1" = -j ]; then echo "$2|PENDING|"; shift; fi; shift\ndone\n',
    "scancel": 'echo "$@" >> "$FAKE_SLURM/cancelled"\n',
    "srun": "exit 0\n",
}


@pytest.fixture
def fake_slurm(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """sbatch / sacct / scancel / srun on PATH that record what submitit hands them: the real
    SlurmExecutor path (submission file, job id parsing, dependency) without a cluster."""
    root = tmp_path / "fake_slurm"
    (root / "bin").mkdir(parents=True)
    for name, body in FAKE_SLURM.items():
        path = root / "bin" / name
        path.write_text("#!/bin/bash\n" + body)
        path.chmod(0o755)
    monkeypatch.setenv("PATH", f"{root / 'bin'}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setenv("FAKE_SLURM", str(root))
    return root


def _noop() -> None:
    return None


def test_sbatch_script_has_the_resources_and_dependency(tmp_path: Path, fake_slurm: Path):
    """What submitit gives sbatch for a job with executor.slurm's settings (paper defaults)."""
    from drift.config import load_config
    from drift.executors.slurm import make_executor

    cfg = load_config("paper", [
        "executor.slurm.partition=gpu", "executor.slurm.account=proj",
        "executor.slurm.additional=[--constraint=a100,--exclusive]",
    ])  # fmt: skip
    executor = make_executor(cfg.executor.slurm, tmp_path / "jobs" / "%j", name="full-s0",
                             tasks_per_node=2, dependency=["101", "102"])  # fmt: skip
    job = executor.submit(_noop)
    assert job.job_id == "101"
    script = (fake_slurm / "job_101.sh").read_text()
    for line in ("--partition=gpu", "--account=proj", "--gpus-per-node=1", "--cpus-per-task=16",
                 "--mem=64GB", "--time=1440", "--ntasks-per-node=2", "--nodes=1",
                 "--dependency=afterok:101:102", "--constraint=a100", "--job-name=full-s0",
                 "--signal=USR2@120"):  # fmt: skip
        assert f"#SBATCH {line}" in script, line
    assert "#SBATCH --exclusive\n" in script
    assert "srun" in script  # one srun task per DDP rank


def test_slurm_without_a_cluster_is_one_line(
    tmp_path: Path, drt_cache: SceneCache, scored_cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    command = ablate_command(tmp_path, drt_cache.root, scored_cache, "--executor", "slurm",
                             grid=str(_grid(tmp_path)))  # fmt: skip
    monkeypatch.setenv("PATH", "/usr/bin:/bin")  # no srun
    result = in_process("drift.cli.ablate", *command[3:])
    assert result.returncode == 2, result.stderr[-2000:]
    assert "no SLURM on this machine" in result.stderr and "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_bad_sbatch_line_is_one_line() -> None:
    from drift.config import load_config
    from drift.errors import ConfigError
    from drift.executors.slurm import job_parameters

    cfg = load_config("smoke", ["executor.slurm.additional=[constraint=a100]"])
    with pytest.raises(ConfigError, match="not an sbatch option"):
        job_parameters(cfg.executor.slurm, name="x")


def test_grid_on_slurm_submits_the_afterok_graph_and_reattaches(
    tmp_path: Path, drt_cache: SceneCache, scored_cache: Path, fake_slurm: Path
) -> None:
    """drift-ablate --executor slurm on a (fake) cluster: every cell is queued at once, Mean of
    48 and w/o Road after Full's job (afterok: the model; the stage 1), the agent after
    nothing; a driver stopped and started again re-attaches to the queued jobs instead of
    submitting them twice; --status lists them."""
    grid = _grid(tmp_path)
    slurm = ["--executor", "slurm", "--set=executor.slurm.poll_s=0.2"]
    command = ablate_command(tmp_path, drt_cache.root, scored_cache, *slurm, grid=str(grid))
    scripts = {}

    def queued(count: int, driver: subprocess.Popen) -> dict[str, str]:
        deadline = time.time() + 120
        while time.time() < deadline and driver.poll() is None:
            found = sorted(fake_slurm.glob("job_*.sh"))
            if len(found) >= count:
                break
            time.sleep(0.2)
        return {p.stem.removeprefix("job_"): p.read_text() for p in fake_slurm.glob("job_*.sh")}

    driver = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    scripts = queued(4, driver)
    time.sleep(1.0)
    driver.send_signal(signal.SIGTERM)
    driver.communicate(timeout=60)
    names = {re.search(r"--job-name=(\S+)", text).group(1): job for job, text in scripts.items()}
    assert set(names) == {"full-s0", "mean48-s0", "no_road-s0", "cv-s0"}, names
    full = names["full-s0"]
    for dependant in ("mean48-s0", "no_road-s0"):
        assert f"--dependency=afterok:{full}\n" in scripts[names[dependant]]
    for independent in ("full-s0", "cv-s0"):
        assert "--dependency" not in scripts[names[independent]]
    # a stopped driver leaves its jobs queued on the cluster (and says so); the next driver
    # re-attaches to those still queued (sacct: PENDING) and submits nothing twice
    assert not (fake_slurm / "cancelled").exists()
    again = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    time.sleep(5.0)  # planned, re-attached and polled a few times: long enough to submit
    again.send_signal(signal.SIGTERM)
    again.communicate(timeout=60)
    assert len(list(fake_slurm.glob("job_*.sh"))) == 4  # nothing submitted twice
    status = in_process("drift.cli.ablate", *ablate_command(
        tmp_path, drt_cache.root, scored_cache, grid=str(grid))[3:], "--status")  # fmt: skip
    assert status.returncode == 0, status.stderr
    assert "0 of 4 cells done" in status.stdout
    assert f"slurm job {full} (attempt 1)" in status.stdout


def test_executor_is_not_hashed():
    """Where a cell runs is not what it computes: the same config hash and stage-1 key."""
    from drift.config import load_config
    from drift.experiments.runs import config_hash

    local = load_config("smoke")
    remote = load_config("smoke", ["executor.kind=slurm", "executor.slurm.gpus_per_node=4"])
    assert config_hash(local) == config_hash(remote)


@pytest.mark.slow  # Table IV three times (four trainings each, tiny), ~6 min on 2 cores
def test_slurm_and_ray_write_the_same_tables_as_local(
    tmp_path: Path, drt_cache: SceneCache, scored_cache: Path
) -> None:
    """drift-ablate --grid component_table --profile smoke on local workers, on submitit's
    LocalExecutor standing in for SLURM, and on a local Ray instance: the same report tables
    (md, tex, csv), byte for byte."""
    grid = "component_table"
    _run(tmp_path / "local", grid, drt_cache, scored_cache, "--jobs", "1")
    _run(tmp_path / "slurm", grid, drt_cache, scored_cache, *SUBMITIT_LOCAL,
         f"--set=executor.slurm.folder={tmp_path / 'sub'}")  # fmt: skip
    _run(tmp_path / "ray", grid, drt_cache, scored_cache, *RAY)
    local = _tables(tmp_path / "local")
    assert set(local) == {"component_table-smoke.md", "component_table-smoke.tex",
                          "component_table-smoke.csv"}  # fmt: skip
    assert _tables(tmp_path / "slurm") == local
    assert _tables(tmp_path / "ray") == local
    experiment = tmp_path / "slurm" / "runs" / "component_table-smoke"
    records = json.loads((experiment / "mean48" / "seed_0" / "jobs.json").read_text())
    full = json.loads((experiment / "full" / "seed_0" / "jobs.json").read_text())
    assert records[-1]["state"] == "done" and records[-1]["executor"] == "slurm"
    assert records[-1]["after_cells"] == ["full/seed_0"]
    assert full[-1]["stdout"].startswith(str(experiment / "full" / "seed_0" / "slurm"))
    status = subprocess.run(
        [*ablate_command(tmp_path / "slurm", drt_cache.root, scored_cache, grid=grid),
         "--status"], capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert status.returncode == 0, status.stderr
    assert "5 of 5 cells done" in status.stdout and "slurm job" in status.stdout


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
        train_root = tmp_path / "runs" / "_train"
        started = list(train_root.rglob("stage1/*")) if train_root.exists() else []
        if workers and started:  # the cell's training has started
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


@pytest.mark.slow  # one grid of two trainings with a preemption, ~1.5 min
def test_preempted_slurm_job_checkpoints_requeues_and_resumes(
    tmp_path: Path, drt_cache: SceneCache, scored_cache: Path
) -> None:
    """SIGUSR2 (SLURM's warning before a time limit or a preemption, --signal=USR2@120) to
    Full's job after its first stage-2 epoch: submitit checkpoints it and requeues it in the
    same job, whose training resumes from its last saved epoch (a stage2-resume log) and gives
    the scores of an uninterrupted run."""
    grid = _grid(tmp_path)
    extra = [*SUBMITIT_LOCAL, "--set=train.stage2_epochs=4"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    preempted = tmp_path / "preempted"
    command = ablate_command(preempted, drt_cache.root, scored_cache, *extra, grid=str(grid))
    driver = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    records = preempted / "runs" / "exec-smoke" / "full" / "seed_0" / "jobs.json"
    train_root = preempted / "runs" / "_train"
    deadline = time.time() + 300
    signalled = False
    while not signalled and time.time() < deadline and driver.poll() is None:
        time.sleep(0.1)
        saved = list(train_root.rglob("stage2/last.ckpt")) if train_root.exists() else []
        # Full trains first (w/o Road waits for its stage 1): the first stage-2 epoch is Full's
        if not records.exists() or not saved:
            continue
        controller = int(json.loads(records.read_text())[0]["job_id"])
        for worker in _children(controller):
            os.kill(worker, signal.SIGUSR2)
            signalled = True
    assert signalled, "stage 2 never saved an epoch"
    out, err = driver.communicate(timeout=900)
    assert driver.returncode == 0, err.decode()[-3000:]
    history = json.loads(records.read_text())
    assert [r["state"] for r in history] == ["done"]  # requeued inside its job, not resubmitted
    run = Path(json.loads((records.parent / "cell.json").read_text())["train_run"])
    assert list(run.glob("logs/stage2-resume*")), "the requeued job did not resume"
    _run(tmp_path / "straight", grid, drt_cache, scored_cache, "--jobs", "1",
         "--set=train.stage2_epochs=4")  # fmt: skip
    assert _tables(preempted) == _tables(tmp_path / "straight")


# Ray's start-up makes its case ~70 s on 2 cores: slow (the grid and data tests cover Ray in CI)
@pytest.mark.parametrize("engine", ["slurm", pytest.param("ray", marks=pytest.mark.slow)])
def test_sweep_trials_run_as_jobs(
    engine: str, tmp_path: Path, drt_cache: SceneCache, scored_cache: Path
) -> None:
    """drift-sweep run --executor: one job (submitit's local stand-in) or Ray task per trial,
    the study reaches --trials, and the best trial is re-scored on test."""
    from optuna.trial import TrialState

    from drift.experiments.sweep.study import create_study, load_sweep
    from drift.experiments.sweep.worker import best_summary_path
    from tests.test_sweep import REPO
    from tests.test_sweep import TINY as SWEEP_TINY

    storage = f"journal:{tmp_path / 'optuna.journal'}"
    create_study(REPO / "sweeps" / "alpha_mix.yaml", storage, "jobs", "smoke", 0, SWEEP_TINY)
    runs = tmp_path / "runs"
    executor = (["--executor", "slurm", "--set=executor.slurm.cluster=local",
                 "--set=executor.slurm.cpus_per_task=1"] if engine == "slurm" else RAY)  # fmt: skip
    command = [sys.executable, "-m", "drift.cli.sweep", "run", "--storage", storage, "--study",
               "jobs", "--trials", "2", "--runs", str(runs), "--train-scenes", str(drt_cache.root),
               "--val-scenes", str(scored_cache), "--test-scenes", str(scored_cache),
               "--no-progress", *executor]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    result = subprocess.run(command, capture_output=True, text=True, timeout=600, env=env)
    assert result.returncode == 0, result.stderr[-3000:]
    trials = load_sweep(storage, "jobs")[0].get_trials()
    assert [t.state for t in trials] == [TrialState.COMPLETE] * 2
    assert len({t.user_attrs["worker"]["pid"] for t in trials}) == 2  # a process per trial
    assert best_summary_path(runs, "jobs").exists()
    if engine == "slurm":
        assert len(list((runs / "sweeps" / "jobs" / "slurm").glob("*/*_result.pkl"))) == 2


@pytest.mark.slow  # one grid of two trainings with a kill, ~2 min
def test_killed_ray_worker_is_retried_and_the_grid_completes(
    tmp_path: Path, drt_cache: SceneCache, scored_cache: Path
) -> None:
    """SIGKILL the Ray worker process that runs Full's cell while it trains: Ray runs the task
    again (executor.ray.max_retries), the cell resumes, the grid completes with every score."""
    grid = _grid(tmp_path)
    command = ablate_command(tmp_path, drt_cache.root, scored_cache, *RAY,
                             "--set=train.stage2_epochs=4", grid=str(grid))  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    driver = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    train_root = tmp_path / "runs" / "_train"
    deadline = time.time() + 300
    killed = False
    while not killed and time.time() < deadline and driver.poll() is None:
        time.sleep(0.2)
        if not (train_root.exists() and list(train_root.rglob("stage2/last.ckpt"))):
            continue
        found = subprocess.run(["pgrep", "-f", "ray::full-s0"], capture_output=True, text=True)
        for pid in found.stdout.split():
            os.kill(int(pid), signal.SIGKILL)
            killed = True
    assert killed, "Full's task was never seen training"
    out, err = driver.communicate(timeout=900)
    assert driver.returncode == 0, err.decode()[-3000:]
    experiment = tmp_path / "runs" / "exec-smoke"
    assert all((experiment / c / "seed_0" / "summary.json").exists()
               for c in ("full", "mean48", "no_road", "cv"))  # fmt: skip
    run = Path(json.loads((experiment / "full" / "seed_0" / "cell.json").read_text())["train_run"])
    assert list(run.glob("logs/stage2-resume*")), "the retried task did not resume"
