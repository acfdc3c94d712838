"""drift-sweep on a real PostgreSQL server (tests/postgres.py starts one in a temporary
directory): two ``drift-sweep run`` worker processes, one SIGKILLed in the middle of a trial,
its trial failed through Optuna's heartbeat by the other worker and its params run again.

Without the server programs or psycopg2 these tests are skipped, except under .ci/run, which
installs both and sets DRIFT_REQUIRE_POSTGRES=1 so that they fail instead.
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator
from datetime import datetime, timedelta
from pathlib import Path
from types import SimpleNamespace
from typing import NoReturn

import optuna
import pytest
from filelock import FileLock
from optuna.trial import TrialState

from drift.errors import DriftError
from drift.experiments.sweep.gate import WORKER_ATTR, trial_lock_dir
from drift.experiments.sweep.study import (
    FINISHED,
    GRACE_ENV,
    HEARTBEAT_ENV,
    HEARTBEAT_GRACE_S,
    HEARTBEAT_INTERVAL_S,
    create_study,
    heartbeat_settings,
    open_storage,
)
from drift.experiments.sweep.worker import best_summary_path
from tests.postgres import REQUIRE_ENV, find_bin_dir, postgres_server
from tests.test_sweep import REPO, TINY, WORKER_TIMEOUT_S, _popen, _worker

HEARTBEAT_S = 1  # the workers' heartbeat here (60 s by default)
GRACE_S = 4  # 3 s of slack over the beat: a loaded CI machine must not fail a live trial
N_TRIALS = 3


def _missing(reason: str) -> NoReturn:
    if os.environ.get(REQUIRE_ENV) == "1":
        pytest.fail(f"{reason} ({REQUIRE_ENV}=1: .ci/run installs it)", pytrace=False)
    pytest.skip(reason)


@pytest.fixture(scope="module")
def postgres_url() -> Iterator[str]:
    bin_dir = find_bin_dir()
    if bin_dir is None:
        _missing(
            "no PostgreSQL server programs (initdb, pg_ctl, postgres) on PATH or in "
            "/usr/lib/postgresql/*/bin; apt-get install postgresql"
        )
    try:
        import psycopg2  # noqa: F401
    except ImportError:
        _missing("no psycopg2 (pip install psycopg2-binary; it is in the dev extra)")
    with postgres_server(bin_dir) as server:
        yield server.url


def test_heartbeat_settings_from_the_environment(tmp_path, monkeypatch):
    assert heartbeat_settings() == (HEARTBEAT_INTERVAL_S, HEARTBEAT_GRACE_S)
    monkeypatch.setenv(HEARTBEAT_ENV, "2")
    monkeypatch.setenv(GRACE_ENV, "5")
    rdb = open_storage(f"sqlite:///{tmp_path / 'h.db'}")
    assert rdb.get_heartbeat_interval() == 2 and rdb.grace_period == 5
    for interval, grace, message in [
        ("0", "5", "at least 1"), ("1.5", "5", "whole number"), ("2", "2", "must exceed"),
    ]:  # fmt: skip
        monkeypatch.setenv(HEARTBEAT_ENV, interval)
        monkeypatch.setenv(GRACE_ENV, grace)
        with pytest.raises(DriftError, match=message):
            open_storage(f"sqlite:///{tmp_path / 'h.db'}")


def test_study_on_postgres(postgres_url):
    """create_study / open_storage on the server: an RDBStorage on PostgreSQL with the heartbeat."""
    study = create_study(REPO / "sweeps" / "alpha_mix.yaml", postgres_url, "pg_plain", "smoke")
    storage = open_storage(postgres_url)
    assert isinstance(storage, optuna.storages.RDBStorage)
    assert storage.engine.dialect.name == "postgresql"
    assert storage.get_heartbeat_interval() == HEARTBEAT_INTERVAL_S
    assert [t.state for t in study.trials] == [TrialState.WAITING]  # the enqueued paper setting


def _by_pid(trials: list[optuna.trial.FrozenTrial], pid: int) -> list[optuna.trial.FrozenTrial]:
    return [
        t
        for t in trials
        if t.state == TrialState.RUNNING and t.user_attrs.get(WORKER_ATTR, {}).get("pid") == pid
    ]


def _training(trials: list[optuna.trial.FrozenTrial]) -> list[optuna.trial.FrozenTrial]:
    """Trials inside their training: "overrides" is set, "train_run" not yet (the trial has its
    prediction and scoring still to do, so it cannot end within the next moment)."""
    return [t for t in trials if "overrides" in t.user_attrs and "train_run" not in t.user_attrs]


def test_killed_worker_trial_is_retried_through_the_heartbeat(
    postgres_url, drt_cache, scored_cache, tmp_path, monkeypatch
):
    """Two workers on one study; one is SIGKILLed while training its trial. Its trial stays
    RUNNING until its heartbeat is GRACE_S old; then the other worker marks it FAIL, Optuna's
    RetryHeartbeatStaleTrialCallback queues its params again, and that worker runs them and
    completes the study's N trials."""
    env = SimpleNamespace(
        root=tmp_path, runs=tmp_path / "runs", train=Path(drt_cache.root), val=Path(scored_cache)
    )
    name = "pg_killed"
    space = REPO / "sweeps" / "drift_temperature.yaml"  # training kind: every trial trains
    create_study(space, postgres_url, name, "smoke", 0, TINY)
    reader = optuna.load_study(study_name=name, storage=open_storage(postgres_url))  # one engine
    monkeypatch.setenv(HEARTBEAT_ENV, str(HEARTBEAT_S))  # _popen passes os.environ on
    monkeypatch.setenv(GRACE_ENV, str(GRACE_S))
    logs = [tmp_path / f"worker{i}.log" for i in range(2)]
    procs = [_popen(_worker(env, postgres_url, name, N_TRIALS, env.runs), log) for log in logs]

    def tails() -> str:
        return "\n".join(f"--- {log.name}\n{log.read_text()[-2000:]}" for log in logs)

    # The workers decide "start a trial or stop" under the study's gate lock (TrialGate). Holding
    # it from the kill until the dead trial's heartbeat is stale makes the survivor's next
    # decision see that trial as dead: it cannot stop early, counting the dead trial as running.
    gate = FileLock(str(trial_lock_dir(postgres_url, env.runs, name) / "gate.lock"))
    deadline = time.monotonic() + WORKER_TIMEOUT_S
    victim = survivor = None
    try:
        while victim is None:
            assert time.monotonic() < deadline, tails()
            assert all(p.poll() is None for p in procs), tails()
            time.sleep(0.05)
            if not _training(reader.get_trials(states=(TrialState.RUNNING,))):
                continue
            assert Path(gate.lock_file).exists()  # the workers' own gate, not a file of ours
            gate.acquire(timeout=WORKER_TIMEOUT_S)
            trials = reader.get_trials()  # under the gate: no worker starts a trial or stops
            for proc, other in (procs, procs[::-1]):
                mine, theirs = _training(_by_pid(trials, proc.pid)), _by_pid(trials, other.pid)
                if mine and theirs and other.poll() is None:  # both workers in a trial
                    victim, survivor = (mine[0], proc), (theirs[0], other)
                    break
            if victim is None:
                gate.release()
        killed_at = datetime.now()
        os.kill(victim[1].pid, signal.SIGKILL)
        assert victim[1].wait(timeout=30) == -signal.SIGKILL
        stuck = {t.number: t.state for t in reader.get_trials()}
        assert stuck[victim[0].number] == TrialState.RUNNING  # what a dead worker leaves behind
        time.sleep(GRACE_S + 1.5)  # its last beat is now older than the grace period
        gate.release()
        assert survivor[1].wait(timeout=WORKER_TIMEOUT_S) == 0, tails()
    finally:
        while gate.is_locked:
            gate.release()
        for proc in procs:
            if proc.poll() is None:  # only after a failure above
                proc.kill()
                proc.wait(timeout=30)

    trials = {t.number: t for t in reader.get_trials()}
    dead = trials[victim[0].number]
    assert dead.state == TrialState.FAIL
    assert dead.datetime_complete >= killed_at + timedelta(seconds=GRACE_S)  # by the heartbeat
    retries = [t for t in trials.values() if t.system_attrs.get("failed_trial") == dead.number]
    assert len(retries) == 1, {n: (t.state, t.system_attrs) for n, t in trials.items()}
    retry = retries[0]
    assert retry.system_attrs["retry_history"] == [dead.number]
    assert retry.params == dead.params == victim[0].params
    assert retry.state == TrialState.COMPLETE
    assert retry.user_attrs[WORKER_ATTR]["pid"] == survivor[1].pid
    assert survivor[0].number != dead.number and trials[survivor[0].number].state in FINISHED
    assert [t.number for t in trials.values() if t.state == TrialState.FAIL] == [dead.number]
    assert sum(t.state in FINISHED for t in trials.values()) == N_TRIALS
    assert not [t for t in trials.values() if t.state in (TrialState.RUNNING, TrialState.WAITING)]
    assert best_summary_path(env.runs, name).exists()  # the last worker out scored the best
