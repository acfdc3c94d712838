"""drift-ablate's library function: run every cell of a grid that is not done, then report.

Layout (ARCHITECTURE.md run directory): ``<runs>/<experiment>/grid.json`` (the grid, profile,
seeds and overrides of the run) and one folder per cell and training seed,
``<runs>/<experiment>/<cell>/seed_<s>/`` with ``cell.json`` (what it ran: training run,
overrides, seeds, config hash), ``predictions/<split>.npz``, ``scores/<split>/scores_{pdms,
epdms}.csv`` + ``summary.json``, ``latency.json`` for latency cells, in a grid with
``proposals: true`` ``proposals/<split>/proposals.csv`` + ``proposals_summary.json`` (every
proposal scored, drift/scoring/proposals.py), and ``summary.json`` last: a cell whose
``summary.json`` exists is done and is never recomputed (a done cell of a grid that asks for
proposal diagnostics and has none yet gets them added, its scores untouched).

Workers: each cell is claimed with a non-blocking file lock (``filelock``; the OS drops it when
a worker dies, so a killed cell is simply redone by the next worker that reaches it). The
worker processes of ``--jobs`` on one host split the cells this way; a cell whose training run
another worker holds waits for it (drift/experiments/runs.py). Across hosts, cells run as SLURM
jobs or Ray tasks instead (drift/executors/cells.py), each one through :func:`run_task`.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from filelock import FileLock, Timeout
from omegaconf import DictConfig
from tqdm import tqdm

from drift.data.atomic import atomic_write_json
from drift.errors import ConfigError, DriftError
from drift.experiments.grid.grid import Cell, Grid
from drift.experiments.runs import Splits, config_hash, ensure_trained

WAIT_S = 5.0  # a worker whose remaining cells are all held by others polls this often


def experiment_name(grid: Grid, profile: str) -> str:
    """``component_table`` for the default profile, ``component_table-smoke`` for another
    (as the data directory names ``data/synth/smoke-test``). Checked again here (drift/names.py):
    a Grid built in code never went through load_grid's name check."""
    from drift.names import path_name

    return path_name(grid.name if profile == "cpu" else f"{grid.name}-{profile}",
                     "experiment name")  # fmt: skip


@dataclass(frozen=True)
class Task:
    cell: Cell
    seed: int
    cfg: DictConfig | None  # the trained model's config; None for an agent cell
    root: Path
    diagnose: bool = False  # the grid asks for proposal diagnostics (grid key ``proposals``)

    closed_loop: Any = None  # the grid's ClosedLoopSpec (grid key ``closed_loop``), or None

    @property
    def done(self) -> bool:
        path = self.root / "summary.json"
        if not path.exists():
            return False
        summary = json.loads(path.read_text())
        if self.diagnose and "proposals" not in summary:
            return False
        return self.closed_loop is None or driven_as_asked(self, summary)


CLOSED_LOOP_SPEC = "closed_loop_spec"  # summary.json: the grid's closed_loop key it was driven by


def spec_record(task: Task) -> dict[str, Any]:
    """The closed-loop spec a cell's episodes were driven by, as summary.json keeps it: a grid
    whose closed_loop key changed (scenes, select, seconds, modes) drives the cell again, its
    episodes of the same scenes and settings reused (drift/closed_loop/run.py resumes)."""
    spec = task.closed_loop
    return {"modes": list(spec.modes), "seconds": float(spec.seconds),
            "scenes": int(spec.scenes), "select": spec.select}  # fmt: skip


def driven_as_asked(task: Task, summary: dict[str, Any]) -> bool:
    """The cell's summary has closed-loop results driven by the grid's current closed_loop key."""
    return "closed_loop" in summary and summary.get(CLOSED_LOOP_SPEC) == spec_record(task)


def cell_config(cell: Cell, profile: str, overrides: list[str], seed: int) -> DictConfig:
    """The resolved training config of a cell (profile + --set + the cell's train overrides)."""
    from drift.config import load_config

    try:
        return load_config(profile, [*overrides, *cell.train, f"seed={seed}"])
    except ConfigError as exc:
        raise ConfigError(f"cell {cell.name!r}: {exc}") from None


def check_inference(cell: Cell, cfg: DictConfig) -> None:
    from drift.config import apply_overrides, validate

    try:
        validate(apply_overrides(cfg, list(cell.inference)))
    except ConfigError as exc:
        raise ConfigError(f"cell {cell.name!r} inference: {exc}") from None


def plan_tasks(
    grid: Grid, profile: str, seeds: list[int], overrides: list[str], experiment_dir: Path
) -> list[Task]:
    """Every (cell, seed) of the grid, each config resolved and checked before anything runs."""
    from drift.names import path_name
    from drift.registry import AGENTS

    tasks = []
    for cell in grid.cells:
        diagnose = grid.proposals and not cell.latency
        closed_loop = None if cell.latency else grid.closed_loop
        path_name(cell.name, "cell name")  # <experiment>/<cell>/ (a Grid built in code too)
        if cell.agent is not None:
            if cell.inference or cell.latency:  # as load_grid: an agent has no model to set
                raise ConfigError(
                    f"cell {cell.name!r}: an agent cell has no model to set at inference or "
                    "time; drop inference/latency"
                )
            if cell.agent not in AGENTS:
                raise ConfigError(
                    f"cell {cell.name!r}: unknown agent {cell.agent!r}; valid agents: "
                    f"{', '.join(AGENTS.names())}"
                )
            tasks.append(Task(cell, 0, None, experiment_dir / cell.name / "seed_0", diagnose,
                              closed_loop))  # fmt: skip
            continue
        for seed in seeds:
            cfg = cell_config(cell, profile, overrides, seed)
            check_inference(cell, cfg)
            root = experiment_dir / cell.name / f"seed_{seed}"
            tasks.append(Task(cell, seed, cfg, root, diagnose, closed_loop))
    return tasks


def _cell_record(
    task: Task, grid: Grid, split: str, train_dir: Path | None, scenes: dict[str, Path]
) -> dict[str, Any]:
    from drift.train.run import training_budget
    from drift.train.rundir import environment

    return {
        "grid": grid.name,
        "cell": task.cell.name,
        "label": task.cell.label,
        "seed": task.seed,
        "split": split,
        "agent": task.cell.agent,
        "train_overrides": list(task.cell.train),
        "inference_overrides": list(task.cell.inference),
        "predict_seed": task.cell.predict_seed,
        "config_hash": config_hash(task.cfg) if task.cfg is not None else None,
        "budget": training_budget(task.cfg) if task.cfg is not None else None,
        "train_run": str(train_dir) if train_dir is not None else None,
        "scenes": {name: str(path) for name, path in scenes.items()},
        "environment": environment(),
    }


def check_existing(task: Task) -> None:
    """A done cell made by another config is refused: nothing is silently mixed or overwritten."""
    record_path = task.root / "cell.json"
    if not record_path.exists() or task.cfg is None:
        return
    record = json.loads(record_path.read_text())
    if record.get("config_hash") != config_hash(task.cfg) or record.get(
        "inference_overrides"
    ) != list(task.cell.inference):
        raise DriftError(
            f"{task.root}: this cell was run with a different config (other --set or grid "
            "edit); use another --runs directory or delete the cell"
        )


def run_task(task: Task, grid: Grid, splits: Splits, runs: Path, progress: bool) -> None:
    """Train (or reuse) the model, predict the grid's split, score it; summary.json last."""
    from drift.experiments.predict import predict_agent, predict_checkpoint
    from drift.experiments.runs import diagnose_split, score_split

    scenes = splits.get(grid.split)
    done = task.root / "summary.json"
    if done.exists():  # done before the grid asked for diagnostics or closed loop: add them only
        summary = json.loads(done.read_text())
        if task.diagnose and "proposals" not in summary:
            summary["proposals"] = diagnose_split(task.root, grid.split, scenes, progress)
        if task.closed_loop is not None and not driven_as_asked(task, summary):
            summary["closed_loop"] = drive_cell(task, scenes, _train_dir(task, runs, splits),
                                                progress)  # fmt: skip
            summary[CLOSED_LOOP_SPEC] = spec_record(task)
        atomic_write_json(done, summary)
        return
    train_dir = None
    if task.cfg is not None:
        train_dir = ensure_trained(task.cfg, runs, splits, progress)
    task.root.mkdir(parents=True, exist_ok=True)
    known = {"train": splits.train, "val": splits.val, "test": splits.test}
    record = _cell_record(
        task, grid, grid.split, train_dir, {k: v for k, v in known.items() if v is not None}
    )
    atomic_write_json(task.root / "cell.json", record)
    summary: dict[str, Any] = {"cell": task.cell.name, "label": task.cell.label,
                               "seed": task.seed, "split": grid.split}  # fmt: skip
    if task.cell.latency:
        from drift.experiments.bench.grid_latency import model_latency

        assert train_dir is not None, "latency cells time a model"
        latency = model_latency(train_dir, scenes, list(task.cell.inference))
        atomic_write_json(task.root / "latency.json", latency)
        summary["latency"] = latency
    else:
        predictions = task.root / "predictions" / f"{grid.split}.npz"
        if task.cell.agent is not None:
            predict_agent(task.cell.agent, scenes, predictions, progress=progress)
        else:
            predict_checkpoint(
                train_dir, scenes, predictions, task.cell.predict_seed,
                list(task.cell.inference), progress=progress,
            )  # fmt: skip
        scores = score_split(scenes, predictions, task.root / "scores" / grid.split, progress)
        summary.update({k: scores[k] for k in ("pdms", "epdms")})
        if task.diagnose:
            summary["proposals"] = diagnose_split(task.root, grid.split, scenes, progress)
        if task.closed_loop is not None:
            summary["closed_loop"] = drive_cell(task, scenes, train_dir, progress)
            summary[CLOSED_LOOP_SPEC] = spec_record(task)
    if train_dir is not None:
        times = train_dir / "train_time.json"
        summary["train_time"] = json.loads(times.read_text()) if times.exists() else {}
    atomic_write_json(task.root / "summary.json", summary)


def _train_dir(task: Task, runs: Path, splits: Splits) -> Path | None:
    from drift.experiments.runs import train_run_dir

    return None if task.cfg is None else train_run_dir(runs, task.cfg, splits.train)


def drive_cell(task: Task, scenes: Path, train_dir: Path | None, progress: bool) -> dict:
    """The cell's closed-loop episodes (drift-sim's run_closed_loop) per mode, in
    ``closed_loop/<mode>/``; their summaries. The human cell drives as the logged human, PDM-Closed
    replans live, a trained cell is its checkpoint with the cell's inference overrides."""
    from drift.closed_loop.run import run_closed_loop

    spec = task.closed_loop
    if task.cell.agent is not None:
        planner = {"human": "logged_human"}.get(task.cell.agent, task.cell.agent)
    else:
        planner = f"checkpoint:{train_dir}"
    out = {}
    for mode in spec.modes:
        out[mode] = run_closed_loop(
            scenes, planner, task.root / "closed_loop" / mode, mode, spec.seconds,
            task.cell.predict_seed, list(task.cell.inference), limit=spec.scenes or None,
            progress=progress, select=spec.select,
        )  # fmt: skip
    return out


def write_grid_record(
    experiment_dir: Path, grid: Grid, profile: str, seeds: list[int], overrides: list[str]
) -> None:
    """grid.json: what the report needs to rebuild the table from this folder alone."""
    record = {
        "grid": grid.raw,
        "grid_name": grid.name,
        "profile": profile,
        "seeds": seeds,
        "overrides": overrides,
    }
    path = experiment_dir / "grid.json"
    if path.exists():
        previous = json.loads(path.read_text())
        if previous.get("profile") != profile or previous.get("overrides") != overrides:
            raise DriftError(
                f"{path}: this experiment was run with profile {previous.get('profile')!r} and "
                f"--set {previous.get('overrides')}; use another --runs directory"
            )
        seeds = sorted(set(previous.get("seeds", [])) | set(seeds))
        record["seeds"] = seeds
    atomic_write_json(path, record)


def prepare_experiment(
    grid: Grid, profile: str, seeds: list[int], overrides: list[str], runs: Path
) -> tuple[Path, list[Task]]:
    """Resolve and check every cell (nothing is written when one is bad), then grid.json."""
    experiment_dir = runs / experiment_name(grid, profile)
    tasks = plan_tasks(grid, profile, seeds, overrides, experiment_dir)
    for task in tasks:
        check_existing(task)
    experiment_dir.mkdir(parents=True, exist_ok=True)
    write_grid_record(experiment_dir, grid, profile, seeds, overrides)
    return experiment_dir, tasks


def training_elsewhere(task: Task, tasks: list[Task], runs: Path, train: Path) -> bool:
    """True when the cell should wait: its training run is locked (another worker trains it), or
    it would adopt a stage 1 that an earlier cell of the grid (or another locked run) has not
    finished yet: Full DRIFT leads, w/o Road adopts its stage 1 once done."""
    from drift.experiments.runs import (
        is_trained,
        stage1_done,
        stage1_key,
        stage1_siblings,
        train_run_dir,
    )
    from drift.train.run import stages

    cfg = task.cfg
    run_dir = train_run_dir(runs, cfg, train)  # keyed by the train data too (runs.py)
    if is_trained(run_dir):
        return False
    if run_dir.parent.exists() and _locked(run_dir):
        return True
    if stage1_done(run_dir) or stages(cfg)[0][0] != 1:
        return False
    key = stage1_key(cfg, train)
    for other in tasks[: tasks.index(task)]:
        if other.cfg is None or other.seed != task.seed:  # stage 1 is shared per seed only
            continue
        leader = train_run_dir(runs, other.cfg, train)
        if leader != run_dir and not stage1_done(leader) and not is_trained(leader):
            if stage1_key(other.cfg, train) == key:
                return True
    if not run_dir.parent.exists():
        return False
    return any(_locked(s) and not stage1_done(s) for s in stage1_siblings(runs, cfg, train))


def _locked(run_dir: Path) -> bool:
    lock = FileLock(str(run_dir) + ".lock", timeout=0)
    try:
        lock.acquire()
    except Timeout:
        return True
    lock.release()
    return False


def run_grid(
    grid: Grid,
    profile: str,
    seeds: list[int],
    runs: str | Path,
    splits: Splits,
    overrides: list[str] | None = None,
    progress: bool = True,
) -> Path:
    """Run every cell of ``grid`` not yet done; returns the experiment directory."""
    overrides = list(overrides or [])
    runs = Path(runs)
    experiment_dir, tasks = prepare_experiment(grid, profile, seeds, overrides, runs)
    pending = [t for t in tasks if not t.done]
    bar = tqdm(total=len(tasks), initial=len(tasks) - len(pending), desc=f"grid {grid.name}",
               unit="cell", disable=not progress, position=0)  # fmt: skip
    while pending:
        progressed = False
        for task in list(pending):
            if task.done:
                pending.remove(task)
                bar.update(1)
                continue
            if task.cfg is not None and training_elsewhere(task, tasks, runs, splits.train):
                continue  # its model is being trained by another worker: take another cell
            task.root.mkdir(parents=True, exist_ok=True)
            lock = FileLock(str(task.root / ".lock"), timeout=0)
            try:
                lock.acquire()
            except Timeout:
                continue  # another worker runs it
            try:
                if not task.done:
                    bar.set_postfix_str(f"{task.cell.name} seed {task.seed}")
                    run_task(task, grid, splits, runs, progress)
            finally:
                lock.release()
            pending.remove(task)
            bar.update(1)
            progressed = True
        if pending and not progressed:
            time.sleep(WAIT_S)  # the rest are held by other workers: wait for them to finish
    bar.close()
    return experiment_dir
