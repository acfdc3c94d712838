"""Which trial a worker may run next: one file lock per trial beside a journal storage, so a
killed worker's RUNNING trial is marked FAIL by the next worker and its parameters re-queued
(Optuna's RetryHeartbeatStaleTrialCallback); RDB storages use Optuna's heartbeat instead."""

from __future__ import annotations

import os
import socket
import warnings
from datetime import datetime
from pathlib import Path

import optuna
from filelock import FileLock, Timeout
from optuna.trial import TrialState

from drift.experiments.sweep.study import FINISHED, MAX_RETRY, journal_path, logger, study_dir

WORKER_ATTR = "worker"  # trial user attribute: {"host", "pid", "trial"} of the running worker
UNCLAIMED_GRACE_S = 120.0  # a RUNNING trial no worker has claimed is dead after this long


class TrialGate:
    """Makes N exact and killed trials visible, with file locks (the OS drops them on death).

    The gate lock is held from "count the finished and running trials" until the next trial is
    claimed, so two workers never both start trial N+1. Each trial holds its own lock while it
    runs; under the gate, a RUNNING trial whose lock is free belongs to a dead worker (journal
    storage; RDB storage has Optuna's heartbeat instead)."""

    def __init__(self, study: optuna.Study, lock_dir: Path, reap: bool, n_trials: int) -> None:
        self.study = study
        self.lock_dir = lock_dir
        self.reap_dead = reap
        lock_dir.mkdir(parents=True, exist_ok=True)
        self.gate = FileLock(str(lock_dir / "gate.lock"))
        self.trial_lock: FileLock | None = None
        self.max_trials = optuna.study.MaxTrialsCallback(
            n_trials, states=(*FINISHED, TrialState.RUNNING)
        )
        self.n_trials = n_trials

    def _trial_lock_path(self, number: int) -> Path:
        return self.lock_dir / f"trial_{number}.lock"

    def enter(self) -> bool:
        """Before the first trial: True (gate held) when the study still needs a trial."""
        self.gate.acquire()
        self.reap()
        active = len(self.study.get_trials(deepcopy=False, states=(*FINISHED, TrialState.RUNNING)))
        if active >= self.n_trials:
            self.gate.release()
            return False
        return True

    def claim(self, trial: optuna.Trial) -> None:
        """First thing in a trial: take its lock, say who runs it, let the next worker in."""
        self.trial_lock = FileLock(str(self._trial_lock_path(trial.number)))
        self.trial_lock.acquire(timeout=60)
        trial.set_user_attr(
            WORKER_ATTR, {"host": socket.gethostname(), "pid": os.getpid(), "trial": trial.number}
        )
        if self.gate.is_locked:
            self.gate.release()

    def __call__(self, study: optuna.Study, trial: optuna.trial.FrozenTrial) -> None:
        """After each trial (its state is stored): free its lock, take the gate, maybe stop."""
        self._release_trial()
        self.gate.acquire()
        self.reap()
        self.max_trials(study, trial)

    def _release_trial(self) -> None:
        if self.trial_lock is not None and self.trial_lock.is_locked:
            self.trial_lock.release()
        self.trial_lock = None

    def close(self) -> None:
        self._release_trial()
        while self.gate.is_locked:
            self.gate.release()

    def reap(self) -> list[int]:
        """Fail the RUNNING trials of dead workers on this host; re-queue their params.

        RDB storage: Optuna's own ``fail_stale_trials`` (heartbeat), before the trials are counted.
        """
        if not self.reap_dead:
            optuna.storages.fail_stale_trials(self.study)  # a no-op without a heartbeat
            return []
        host, now, reaped = socket.gethostname(), datetime.now(), []
        for trial in self.study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
            worker = trial.user_attrs.get(WORKER_ATTR)
            if isinstance(worker, dict) and worker.get("trial") == trial.number:
                if worker.get("host") != host:
                    continue  # its lock may not be visible from here; its host's workers reap it
            elif (
                trial.datetime_start
                and (now - trial.datetime_start).total_seconds() < UNCLAIMED_GRACE_S
            ):
                continue
            lock = FileLock(str(self._trial_lock_path(trial.number)))
            try:
                lock.acquire(timeout=0)
            except Timeout:
                continue  # its worker is alive
            try:
                running = {
                    t.number
                    for t in self.study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
                }
                if trial.number not in running:
                    continue
                failed = self.study.tell(trial.number, state=TrialState.FAIL)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                    optuna.storages.RetryHeartbeatStaleTrialCallback(max_retry=MAX_RETRY)(
                        self.study, failed
                    )
                reaped.append(trial.number)
                logger.warning(
                    f"Trial {trial.number} was left RUNNING by a dead worker "
                    f"({worker.get('pid') if isinstance(worker, dict) else 'unclaimed'}); "
                    "marked FAIL, its params are queued again"
                )
            finally:
                lock.release()
        return reaped


def trial_lock_dir(storage: str, runs: str | Path, study_name: str) -> Path:
    path = journal_path(storage)
    if path is not None:  # beside the journal: every worker of the study sees the same locks
        return path.parent / f"{path.name}.locks" / study_name
    return study_dir(runs, study_name) / "locks"
