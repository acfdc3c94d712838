"""drift-ablate on one host in several worker processes: :func:`run_grid` (ablate.py) in each,
the cells split between them by their file locks, one progress bar over the cells here."""

from __future__ import annotations

import time
from pathlib import Path

from tqdm import tqdm

from drift.errors import DriftError
from drift.experiments.grid.ablate import prepare_experiment, run_grid
from drift.experiments.grid.grid import Grid
from drift.experiments.runs import Splits


def _worker(args: tuple) -> None:  # pragma: no cover - runs in a spawned process
    import sys

    from drift.errors import DriftError
    from drift.experiments.grid.grid import load_grid

    grid_file, profile, seeds, runs, splits, overrides, threads = args
    import torch

    torch.set_num_threads(threads)
    try:
        run_grid(load_grid(grid_file), profile, seeds, runs, splits, overrides, progress=False)
    except DriftError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(exc.exit_code)


def default_jobs() -> int:
    """2 workers on a CPU machine with ≥ 2 cores (1-thread torch is as fast per process as
    2 threads here for these small models, so 2 processes train 2 cells at once); 1 on a GPU."""
    import os

    import torch

    if torch.cuda.is_available():
        return 1
    return 2 if (os.cpu_count() or 1) >= 2 else 1


def run_grid_jobs(
    grid: Grid,
    profile: str,
    seeds: list[int],
    runs: str | Path,
    splits: Splits,
    overrides: list[str] | None = None,
    jobs: int = 1,
    progress: bool = True,
) -> Path:
    """run_grid in ``jobs`` worker processes on one run directory (cells split by their locks);
    torch threads per worker = cores // jobs. One bar over cells in this process."""
    import multiprocessing
    import os

    from drift.data.workers import sigterm_as_interrupt, stop_processes, worker_process

    overrides = list(overrides or [])
    if jobs <= 1:
        return run_grid(grid, profile, seeds, runs, splits, overrides, progress)
    runs = Path(runs)
    experiment_dir, tasks = prepare_experiment(grid, profile, seeds, overrides, runs)
    threads = max(1, (os.cpu_count() or 1) // jobs)
    context = multiprocessing.get_context("spawn")
    args = (str(grid.path), profile, seeds, str(runs), splits, overrides, threads)
    workers = [context.Process(target=worker_process, args=(_worker, args)) for _ in range(jobs)]
    bar = tqdm(total=len(tasks), desc=f"grid {grid.name} ({jobs} workers)", unit="cell",
               disable=not progress)  # fmt: skip
    # Ctrl-C and SIGTERM stop the workers (drift/data/workers.py): a killed cell holds no lock
    # and is redone by the next run; finished cells are kept
    with sigterm_as_interrupt():
        try:
            for worker in workers:
                worker.start()
            while any(w.is_alive() for w in workers):
                done = sum(t.done for t in tasks)
                if done != bar.n:
                    bar.update(done - bar.n)
                time.sleep(2.0)
        except BaseException:
            stop_processes(workers)
            raise
        finally:
            bar.update(sum(t.done for t in tasks) - bar.n)
            bar.close()
    failed = [w.exitcode for w in workers if w.exitcode != 0]
    if failed:
        raise DriftError(
            f"{len(failed)} of {jobs} grid workers failed (exit codes {failed}); finished "
            "cells are kept: fix the error above and rerun the same command to resume"
        )
    return experiment_dir
