"""A sweep's trials as SLURM jobs (submitit) or Ray tasks: one trial per job (issue 17 item 2).

Each job joins the study (its storage: PostgreSQL for many hosts, docs/sweeps.md) and runs
exactly one trial with :func:`run_worker` (``max_trials=1``); the study's own trial gate keeps
the total at ``--trials``. This driver keeps up to ``n_trials`` minus the finished trials in
flight, submits another job when one ends, and re-scores the best trial on test at the end.
A killed trial is failed (Optuna's heartbeat on RDB, the trial's file lock on a journal) and
its parameters are tried again by the next job (RetryHeartbeatStaleTrialCallback).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from drift.errors import DriftError
from drift.experiments.runs import Splits


def run_trial(storage: str, study: str, n_trials: int, runs: str, splits: Splits,
              threads: int) -> dict[str, int]:  # fmt: skip
    """The body of one job or task: one trial of the study."""
    import torch

    from drift.experiments.sweep.worker import run_worker

    torch.set_num_threads(max(1, int(threads)))
    return run_worker(storage, study, n_trials, runs, None, False, splits=splits, workers=1,
                      best=False, max_trials=1)  # fmt: skip


def _ray_trial(*args: Any) -> dict[str, int]:
    return run_trial(*args)


def run_trials_on_executor(
    executor: Any,
    storage: str,
    study: str,
    n_trials: int,
    runs: str | Path,
    splits: Splits,
    progress: bool = True,
    best: bool = True,
) -> dict[str, int]:
    """Run the study to ``n_trials`` finished trials on ``executor`` (slurm or ray); the
    study's trial counts by state, as :func:`run_worker` returns them."""
    from tqdm import tqdm

    from drift.experiments.sweep.study import load_sweep, study_dir, trial_counts
    from drift.experiments.sweep.worker import best_on_test

    if n_trials < 1:
        raise DriftError(f"--trials {n_trials}: need at least 1")
    kind = str(executor.kind)

    def finished() -> dict[str, int]:
        return trial_counts(load_sweep(storage, study)[0])

    folder = study_dir(runs, study) / "slurm" / "%j"
    submit, state, cancel, close = _engine(kind, executor, folder)
    max_failures = (int(executor.slurm.max_resubmits) + 1) * n_trials
    threads = (int(executor.slurm.cpus_per_task) if kind == "slurm"
               else max(1, int(float(executor.ray.num_cpus))))  # fmt: skip
    args = (storage, study, n_trials, str(runs), splits, threads)
    flight: list[Any] = []
    failures = 0
    counts = finished()
    bar = tqdm(total=n_trials, initial=min(n_trials, counts["complete"] + counts["pruned"]),
               desc=f"sweep {study} ({kind})", unit="trial", disable=not progress)  # fmt: skip
    try:
        while True:
            counts = finished()
            done = counts["complete"] + counts["pruned"]
            bar.update(min(done, n_trials) - bar.n)
            if done >= n_trials and not flight:
                break
            for _ in range(max(0, n_trials - done - len(flight))):
                flight.append(submit(args))
            time.sleep(0.5 if kind == "ray" else float(executor.slurm.poll_s))
            for handle in list(flight):
                outcome = state(handle)
                if outcome == "running":
                    continue
                flight.remove(handle)
                if outcome == "failed":
                    failures += 1
                    if failures > max_failures:
                        raise DriftError(
                            f"sweep {study}: {failures} trial jobs failed; see the logs under "
                            f"{folder.parent} and rerun to continue"
                        )
    except BaseException:
        for handle in flight:
            cancel(handle)
        raise
    finally:
        bar.close()
        close()
    if best and counts["complete"] and splits.test is not None:
        best_on_test(storage, study, runs, splits=splits, progress=progress)
    return finished()


def _engine(kind: str, executor: Any, folder: Path):  # noqa: ANN202
    """(submit, state, cancel, close) for one trial job on ``kind``."""
    from drift.executors.engines import SubmititEngine, ray_task_state

    if kind == "slurm":
        from drift.executors.slurm import make_executor

        slurm = executor.slurm
        jobs = make_executor(slurm, folder, name="trial")

        def submit(args: tuple) -> Any:
            return jobs.submit(run_trial, *args)

        return submit, SubmititEngine.state, (lambda job: job.cancel(check=False)), (lambda: None)
    if kind == "ray":
        from drift.executors.ray_cluster import ray_session

        session = ray_session(executor.ray)
        ray = session.__enter__()
        remote = ray.remote(num_cpus=float(executor.ray.num_cpus),
                            num_gpus=float(executor.ray.num_gpus),
                            max_retries=int(executor.ray.max_retries))(_ray_trial)  # fmt: skip

        def ray_state(ref: Any) -> str:
            return ray_task_state(ray, ref)

        return ((lambda args: remote.remote(*args)), ray_state,
                (lambda ref: ray.cancel(ref, force=True)),
                (lambda: session.__exit__(None, None, None)))  # fmt: skip
    raise DriftError(f"executor {kind!r}: sweeps run locally with drift-sweep run workers")
