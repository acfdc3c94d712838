"""A grid's cells as a graph of SLURM jobs (submitit) or Ray tasks (issue 17 item 2).

Each pending (cell, seed) is one job or task that runs :func:`run_task` (drift/experiments/grid
/ablate.py) exactly as a local worker does, on the shared run directory. A cell whose model
another cell of the grid trains (``from:`` cells, or a second cell resolving to the same
training run) or whose stage 1 it adopts (Table IV's w/o Road) starts after that cell's job:
SLURM ``--dependency=afterok:<id>``, or on Ray the upstream task's result passed as an
argument. Nothing polls a lock; only this driver reads job states (every ``poll_s``).

Failures: a job killed, or failed on a node, is submitted again (``max_resubmits``; its
dependants, which SLURM would leave pending forever, are cancelled and submitted again after
it); a SLURM job at its time limit or preempted checkpoints and requeues itself (submitit), and
the training resumes from its last saved epoch (drift/train/run.py). Ray retries a task whose
worker died by itself (``executor.ray.max_retries``).

Stopping the driver (Ctrl-C, SIGTERM) stops its Ray tasks and local processes; SLURM jobs stay
queued, and the command run again waits for them.

Records: every submission is appended to ``<cell>/seed_<s>/jobs.json`` (executor, job id,
attempt, state, log files); ``drift-ablate --status`` lists them. A driver stopped and
started again re-attaches to its SLURM jobs still queued or running instead of submitting
them twice. The engines are in ``engines.py``.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from drift.data.atomic import atomic_write_json
from drift.errors import DriftError
from drift.experiments.grid.ablate import Task, prepare_experiment
from drift.experiments.grid.grid import Grid
from drift.experiments.runs import Splits

JOBS_FILE = "jobs.json"
RANK_WAIT_S = 600.0  # a DDP rank > 0 waits this long for rank 0 to claim the training run


# ---- the dependency graph ------------------------------------------------------------------------
def cell_dependencies(tasks: list[Task], runs: Path, train: Path) -> dict[int, list[int]]:
    """For each task index, the earlier task indices whose job must finish first: the first
    earlier task with the same training run (it trains the model), else the first earlier task
    of the same seed whose stage 1 this run adopts (runs.py stage1_key). Trained runs and agent
    cells depend on nothing."""
    from drift.experiments.runs import is_trained, stage1_done, stage1_key, train_run_dir
    from drift.train.run import stages

    run_dirs = {i: train_run_dir(runs, t.cfg, train) for i, t in enumerate(tasks) if t.cfg}
    deps: dict[int, list[int]] = {i: [] for i in range(len(tasks))}
    for i, task in enumerate(tasks):
        if task.cfg is None or is_trained(run_dirs[i]):
            continue
        trainer = next((j for j in range(i) if run_dirs.get(j) == run_dirs[i]), None)
        if trainer is not None:
            deps[i].append(trainer)
            continue
        if stage1_done(run_dirs[i]) or stages(task.cfg)[0][0] != 1:
            continue
        key = stage1_key(task.cfg, train)
        leader = next(
            (j for j in range(i) if tasks[j].cfg is not None and tasks[j].seed == task.seed
             and run_dirs[j] != run_dirs[i] and not stage1_done(run_dirs[j])
             and stage1_key(tasks[j].cfg, train) == key),
            None,
        )  # fmt: skip
        if leader is not None:
            deps[i].append(leader)
    return deps


# ---- what runs in the job ----------------------------------------------------------------------
@dataclass(frozen=True)
class CellSpec:
    """Everything a job needs to find its cell again (picklable: paths and names)."""

    grid_file: str
    profile: str
    seeds: tuple[int, ...]
    runs: str
    splits: Splits
    overrides: tuple[str, ...]
    cell: str
    seed: int
    threads: int = 1


def find_task(spec: CellSpec) -> tuple[Grid, Task]:
    from drift.experiments.grid.ablate import experiment_name, plan_tasks
    from drift.experiments.grid.grid import load_grid

    grid = load_grid(spec.grid_file)
    experiment_dir = Path(spec.runs) / experiment_name(grid, spec.profile)
    tasks = plan_tasks(grid, spec.profile, list(spec.seeds), list(spec.overrides), experiment_dir)
    for task in tasks:
        if task.cell.name == spec.cell and task.seed == spec.seed:
            return grid, task
    raise DriftError(f"grid {grid.name}: no cell {spec.cell!r} seed {spec.seed} any more")


def run_cell(spec: CellSpec) -> str:
    """The body of one cell's job or task: the cell under its lock, as a local worker runs it.
    Under SLURM with several tasks (a DDP cell), rank 0 runs the cell and the other ranks join
    its training only (Lightning reads their ranks from SLURM's environment)."""
    import torch
    from filelock import FileLock, Timeout

    from drift.experiments.grid.ablate import run_task

    torch.set_num_threads(max(1, int(spec.threads)))
    grid, task = find_task(spec)
    rank = int(os.environ.get("SLURM_PROCID", "0"))
    if rank != 0:
        _join_training(task, spec)
        return "rank"
    task.root.mkdir(parents=True, exist_ok=True)
    if task.done:
        return "done"
    lock = FileLock(str(task.root / ".lock"), timeout=0)
    try:
        lock.acquire()
    except Timeout:
        raise DriftError(f"{task.root}: another worker runs this cell") from None
    try:
        if not task.done:
            _mark_ready(task, spec)
            run_task(task, grid, spec.splits, Path(spec.runs), progress=False)
    finally:
        lock.release()
    return "done"


def _ready_marker(task: Task, spec: CellSpec) -> Path:
    return task.root / f".ranks-ready-{os.environ.get('SLURM_JOB_ID', 'local')}"


def _mark_ready(task: Task, spec: CellSpec) -> None:
    """Rank 0 of a multi-task job: train with the other ranks, telling them when the run is
    claimed and its stage 1 adopted (so every rank trains the same stages)."""
    if int(os.environ.get("SLURM_NTASKS", "1")) > 1 and task.cfg is not None:
        from drift.experiments.runs import ensure_trained

        marker = _ready_marker(task, spec)
        ensure_trained(task.cfg, Path(spec.runs), spec.splits, progress=False,
                       before_train=lambda: marker.write_text("rank 0\n"))  # fmt: skip


def _join_training(task: Task, spec: CellSpec) -> None:
    """A DDP rank > 0: wait until rank 0 holds the training run (and adopted a stage 1), then
    train with it (drift/train/run.py is rank-aware: rank 0 alone writes weights)."""
    from drift.experiments.runs import is_trained, train_run_dir
    from drift.train.run import train

    if task.cfg is None:
        return
    run_dir = train_run_dir(Path(spec.runs), task.cfg, spec.splits.train)
    deadline = time.monotonic() + RANK_WAIT_S
    marker = _ready_marker(task, spec)
    while not marker.exists() and not is_trained(run_dir):
        if time.monotonic() > deadline:
            raise DriftError(f"{task.root}: rank 0 did not start within {RANK_WAIT_S:.0f} s")
        time.sleep(1.0)
    if not is_trained(run_dir):
        train(task.cfg, run_dir, spec.splits.train, None, progress=False)


# ---- the driver ------------------------------------------------------------------------------------
def _records(task: Task) -> list[dict]:
    path = task.root / JOBS_FILE
    if not path.exists():
        return []
    try:
        records = json.loads(path.read_text())
    except (OSError, ValueError):
        return []
    return records if isinstance(records, list) else []


def _write_record(task: Task, record: dict) -> None:
    records = [r for r in _records(task) if r.get("job_id") != record["job_id"]]
    task.root.mkdir(parents=True, exist_ok=True)
    atomic_write_json(task.root / JOBS_FILE, [*records, record])


def run_grid_on_executor(
    executor: Any,
    grid: Grid,
    profile: str,
    seeds: list[int],
    runs: str | Path,
    splits: Splits,
    overrides: list[str] | None = None,
    progress: bool = True,
) -> Path:
    """Every pending cell of ``grid`` as a job (``executor.kind`` slurm) or a task (ray);
    returns the experiment directory once every cell is done. Raises DriftError naming the
    cells that failed more than ``max_resubmits`` times (finished cells are kept)."""
    overrides = list(overrides or [])
    runs = Path(runs)
    experiment_dir, tasks = prepare_experiment(grid, profile, seeds, overrides, runs)
    from drift.executors.engines import RayEngine, SubmititEngine

    kind = str(executor.kind)
    if kind == "ray":
        from drift.executors.ray_cluster import ray_session

        with ray_session(executor.ray) as ray:
            engine: Any = RayEngine(ray, executor.ray)
            threads = max(1, int(float(executor.ray.num_cpus)))
            _drive(engine, tasks, grid, profile, seeds, runs, splits, overrides, threads,
                   int(executor.slurm.max_resubmits), 0.5, progress)  # fmt: skip
    elif kind == "slurm":
        engine = SubmititEngine(executor.slurm)
        threads = int(executor.slurm.cpus_per_task)
        poll = float(executor.slurm.poll_s) if engine.cluster == "slurm" else 0.5
        _drive(engine, tasks, grid, profile, seeds, runs, splits, overrides, threads,
               int(executor.slurm.max_resubmits), poll, progress)  # fmt: skip
    else:
        raise DriftError(f"executor {kind!r}: grids run on local processes with --jobs instead")
    return experiment_dir


def _drive(engine, tasks, grid, profile, seeds, runs, splits, overrides, threads,  # noqa: ANN001
           max_resubmits, poll_s, progress) -> None:  # fmt: skip
    from drift.executors.engines import Submitted

    deps = cell_dependencies(tasks, runs, splits.train)
    done = {i for i, t in enumerate(tasks) if t.done}
    failures: dict[int, int] = {}
    given_up: dict[int, str] = {}
    flight: dict[int, Submitted] = {}
    for i, task in enumerate(tasks):  # a restarted driver: SLURM jobs still queued or running
        if i in done:
            continue
        for record in reversed(_records(task)):
            handle = engine.reattach(record, task)
            if handle is not None:
                flight[i] = Submitted(handle, record["job_id"], int(record["attempt"]), record)
            break
    bar = tqdm(total=len(tasks), initial=len(done), desc=f"grid {grid.name} ({engine.kind})",
               unit="cell", disable=not progress)  # fmt: skip

    def spec(task: Task) -> CellSpec:
        return CellSpec(str(grid.path), profile, tuple(seeds), str(runs), splits,
                        tuple(overrides), task.cell.name, task.seed, threads)  # fmt: skip

    def blocked(i: int) -> bool:
        return any(d in given_up or blocked(d) for d in deps[i])

    try:
        while len(done) + len(given_up) + sum(blocked(i) for i in range(len(tasks))
                                              if i not in done and i not in given_up) < len(tasks):  # fmt: skip
            for i, task in enumerate(tasks):  # submit what may start (or, on SLURM, be queued)
                if i in done or i in flight or i in given_up or blocked(i):
                    continue
                waiting = [d for d in deps[i] if d not in done]
                if waiting and not (engine.eager and all(d in flight for d in waiting)):
                    continue
                attempt = failures.get(i, 0) + 1
                handle, job_id, extra = engine.submit(
                    task, spec(task), [flight[d] for d in waiting]
                )
                record = {"executor": engine.kind, "job_id": job_id, "attempt": attempt,
                          "after": [flight[d].job_id for d in waiting],
                          "after_cells": [f"{tasks[d].cell.name}/seed_{tasks[d].seed}" for d in deps[i]],
                          "state": "submitted",
                          "submitted": time.strftime("%Y-%m-%dT%H:%M:%S"), **extra}  # fmt: skip
                flight[i] = Submitted(handle, job_id, attempt, record)
                _write_record(task, record)
            time.sleep(poll_s)
            for i in list(flight):
                submitted = flight[i]
                state = engine.state(submitted.handle)
                if state == "running":
                    continue
                del flight[i]
                task = tasks[i]
                if state == "done" and task.done:
                    done.add(i)
                    bar.update(1)
                    _write_record(task, {**submitted.record, "state": "done"})
                    continue
                error = engine.error(submitted.handle) or "the job ended without the cell done"
                _write_record(task, {**submitted.record, "state": "failed", "error": error})
                for j in [j for j in flight if i in deps[j]]:  # dependants never start: redo
                    engine.cancel(flight[j].handle)
                    _write_record(tasks[j], {**flight.pop(j).record, "state": "cancelled"})
                failures[i] = failures.get(i, 0) + 1
                if failures[i] > max_resubmits:
                    given_up[i] = error
                else:  # said with or without a progress bar: a resubmission is news
                    tqdm.write(f"{task.cell.name} seed {task.seed}: job {submitted.job_id} "
                               f"failed ({error}); submitting it again", file=sys.stderr)  # fmt: skip
    except BaseException:
        if engine.detached:  # SLURM jobs outlive their driver: a rerun re-attaches to them
            ids = " ".join(s.job_id for s in flight.values())
            if ids:
                print(f"{len(flight)} SLURM job(s) stay queued or running ({ids}); rerun the same "
                      f"command to wait for them again, or scancel {ids}", file=sys.stderr)  # fmt: skip
        else:  # Ray tasks and local processes end with this driver: stop them now
            for submitted in flight.values():
                engine.cancel(submitted.handle)
        raise
    finally:
        bar.close()
    if given_up:
        names = ", ".join(f"{tasks[i].cell.name} seed {tasks[i].seed} ({e})"
                          for i, e in given_up.items())  # fmt: skip
        raise DriftError(
            f"{len(given_up)} cell(s) failed {max_resubmits + 1} times: {names}; finished cells "
            f"are kept, their logs are in <cell>/seed_<s>/{JOBS_FILE}: fix and rerun to resume"
        )


def grid_status(experiment_dir: Path, tasks: list[Task]) -> list[dict]:
    """One row per (cell, seed): done or not, and its last recorded job."""
    rows = []
    for task in tasks:
        records = _records(task)
        last = records[-1] if records else {}
        rows.append({
            "cell": task.cell.name, "seed": task.seed,
            "state": "done" if task.done else (last.get("state") or "pending"),
            "executor": last.get("executor", ""), "job_id": last.get("job_id", ""),
            "attempt": last.get("attempt", ""), "log": last.get("stderr", ""),
        })  # fmt: skip
    return rows
