"""drift-sweep: Optuna studies on a journal, real tiny training and real scoring.

Train on the 30-scene ``drt_cache``; the 12-scene ``scored_cache`` (metric cache) serves as val
and test. Workers are real ``drift-sweep run`` processes.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import optuna
import pytest
from optuna.trial import TrialState

from drift.cli import run as run_cli
from drift.cli.sweep import main
from drift.data.cache import SceneCache
from drift.data.predictions import load_predictions
from drift.errors import DriftError
from drift.experiments.runs import Splits
from drift.experiments.sweep.gate import WORKER_ATTR
from drift.experiments.sweep.study import (
    FINISHED,
    HEARTBEAT_INTERVAL_S,
    create_study,
    load_sweep,
    open_storage,
    study_dir,
)
from drift.experiments.sweep.worker import best_summary_path, run_worker, scene_chunks

# pytest-xdist (pyproject.toml): the module on one worker, the studies share one base model
pytestmark = pytest.mark.xdist_group("test_sweep")

REPO = Path(__file__).resolve().parents[1]
TINY = [
    "train.batch_size=8",
    "train.limit_train_batches=2",
    "train.stage1_epochs=1",
    "train.stage2_epochs=1",
]
WORKER_TIMEOUT_S = 240


@pytest.fixture(scope="module")
def env(tmp_path_factory, drt_cache, scored_cache) -> SimpleNamespace:
    root = tmp_path_factory.mktemp("sweep")
    return SimpleNamespace(
        root=root, runs=root / "runs", train=Path(drt_cache.root), val=Path(scored_cache)
    )


def _create(env: SimpleNamespace, space: str, journal: str, study: str) -> str:
    storage = f"journal:{env.root / journal}"
    create_study(REPO / "sweeps" / space, storage, study, "smoke", 0, TINY)
    return storage


def _worker(
    env: SimpleNamespace, storage: str, study: str, n: int, runs: Path, *extra: str
) -> list[str]:
    return [
        sys.executable, "-m", "drift.cli.sweep", "run", "--storage", storage, "--study", study,
        "--trials", str(n), "--runs", str(runs), "--train-scenes", str(env.train),
        "--val-scenes", str(env.val), "--test-scenes", str(env.val), "--no-progress", *extra,
    ]  # fmt: skip


def _popen(cmd: list[str], log: Path) -> subprocess.Popen:
    child_env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    with open(log, "wb") as handle:
        return subprocess.Popen(
            cmd, cwd=REPO, env=child_env, stdout=handle, stderr=subprocess.STDOUT
        )


def _trials(storage: str, study: str) -> list[optuna.trial.FrozenTrial]:
    return load_sweep(storage, study)[0].get_trials()


def test_two_workers_finish_n_trials_between_them(env):
    storage = _create(env, "alpha_mix.yaml", "two.journal", "two_workers")
    logs = [env.root / f"worker{i}.log" for i in range(2)]
    procs = [_popen(_worker(env, storage, "two_workers", 4, env.runs), log) for log in logs]
    for proc, log in zip(procs, logs, strict=True):
        assert proc.wait(timeout=WORKER_TIMEOUT_S) == 0, log.read_text()[-3000:]
    trials = _trials(storage, "two_workers")
    finished = [t for t in trials if t.state in FINISHED]
    assert len(finished) == 4, [(t.number, t.state) for t in trials]
    assert not [t for t in trials if t.state in (TrialState.RUNNING, TrialState.FAIL)]
    params = [tuple(sorted(t.params.items())) for t in finished]
    assert len(set(params)) == 4
    assert finished[0].params == {"alpha_low": 0.5, "alpha_high": 0.9, "count_low": 32}  # enqueued
    assert len({t.user_attrs[WORKER_ATTR]["pid"] for t in finished}) == 2  # both worked
    # the base model was trained once, and every trial predicted with it
    shared = env.runs / "_train" / "smoke"  # <data key>/<config hash>/seed_0
    train_runs = [p for p in shared.glob("*/*") if p.is_dir()]
    assert len(train_runs) == 1
    assert {t.user_attrs["train_run"] for t in finished} == {str(train_runs[0] / "seed_0")}
    for t in finished:
        assert t.user_attrs["overrides"][1].startswith("model.inference.counts=")
        counts = [
            int(c) for c in t.user_attrs["overrides"][1].split("=[")[1].rstrip("]").split(",")
        ]
        assert sum(counts) == 48
    # the last worker out re-scored the best trial on test
    best = best_summary_path(env.runs, "two_workers")
    summary = json.loads(best.read_text())
    study = load_sweep(storage, "two_workers")[0]
    assert summary["trial"] == study.best_trial.number
    assert summary["val"]["score"] == pytest.approx(study.best_value)
    assert summary["test"]["pdms"]["scenes"] == 12
    assert (best.parent / "scores" / "test" / "scores_pdms.csv").exists()
    # drift-report (no arguments) puts the scored study, with its test scores, in sweeps.md
    from drift.cli.report import main as report_main

    reports = env.runs / "reports"
    assert run_cli(report_main, ["--runs", str(env.runs), "--out", str(reports)]) == 0
    text = (reports / "sweeps.md").read_text()
    assert "| two_workers | inference | val PDMS | " in text
    assert f"PDMS {100 * summary['test']['pdms']['score']:.1f} [" in text


def _sweeps_csv(path: Path) -> dict[str, list[dict[str, str]]]:
    """sweeps.csv's tables (blank-line separated, each with its header) by their title."""
    tables: dict[str, list[dict[str, str]]] = {}
    for block in path.read_text().strip().split("\n\n"):
        for row in csv.DictReader(block.splitlines()):
            tables.setdefault(row["table"], []).append(row)
    return tables


def test_sweep_report_from_a_real_study(env, tmp_path, capsys):
    """drift-report --sweeps: trial counts and the best value as Optuna has them, trial 0 beside
    the best, the test scores of drift-sweep best, figures, and --from-data byte for byte."""
    from drift.cli.report import main as report_main
    from drift.experiments.sweep.study import trial_counts

    storage = _create(env, "alpha_mix.yaml", "report.journal", "report")
    splits = Splits(train=env.train, val=env.val, test=env.val)
    run_worker(storage, "report", 3, env.runs, progress=False, splits=splits)  # base model shared
    study = load_sweep(storage, "report")[0]
    counts = trial_counts(study)
    out = tmp_path / "reports"
    args = ["--sweeps", "report", "--storage", storage, "--runs", str(env.runs), "--out", str(out)]
    assert run_cli(report_main, args) == 0
    tables = _sweeps_csv(out / "sweeps.csv")
    summary = next(rows for title, rows in tables.items() if title.startswith("Sweeps:"))[0]
    assert float(summary["best_value"]) == study.best_value
    assert int(summary["best_trial"]) == study.best_trial.number
    for state in ("complete", "pruned", "fail"):
        assert int(summary[f"trials_{state}"]) == counts[state]
    trial0 = study.trials[0]  # the enqueued paper setting
    assert trial0.params == {"alpha_low": 0.5, "alpha_high": 0.9, "count_low": 32}
    if trial0.state == TrialState.COMPLETE:
        assert float(summary["trial0_value"]) == trial0.value
        assert float(summary["best_minus_trial0"]) == pytest.approx(study.best_value - trial0.value)
    best = json.loads(best_summary_path(env.runs, "report").read_text())
    assert float(summary["test_pdms"]) == best["test"]["pdms"]["score"]
    assert summary["profile"] == "smoke" and summary["storage"] == storage
    assert summary["git SHA"] not in ("", "–") and summary["hardware"] not in ("", "–")
    top = tables["Study report: the top 5 trials by val PDMS, and trial 0"]
    assert float(top[0]["val_score"]) == study.best_value and top[0]["rank"] == "1"
    text = (out / "sweeps.md").read_text()
    assert "Generated by `drift-report`" in text
    assert "| alpha_low | float | [0.3, 0.7] | no |" in text
    values = {t.value for t in study.trials if t.state == TrialState.COMPLETE}
    ranked = counts["complete"] >= 2 and len(values) >= 2  # importances need trials that differ
    for figure in ("history", "slice") + (("importance",) if ranked else ()):
        png = out / "figures" / f"sweeps_report_{figure}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"(figures/{png.name})" in text
    assert ("report: no parameter importance figure" in text) == (not ranked)
    assert (out / "figures" / "sweeps_report_importance.png").exists() == ranked
    # without the storage: the same bytes from reports/data/sweeps.json.xz
    journal = env.root / "report.journal"
    journal.rename(journal.with_suffix(".moved"))
    try:
        again = tmp_path / "again"
        assert run_cli(report_main, ["--from-data", str(out / "data"), "--out", str(again)]) == 0
    finally:
        journal.with_suffix(".moved").rename(journal)
    for suffix in (".md", ".tex", ".csv"):
        assert (again / f"sweeps{suffix}").read_bytes() == (out / f"sweeps{suffix}").read_bytes()
    capsys.readouterr()


def test_sweep_figures_draw_importances(tmp_path):
    """Trials that differ (told to the study by hand, no training): the importance figure is
    drawn with Optuna's own PED-ANOVA evaluator (no scikit-learn), and trial 0 is found."""
    from optuna.distributions import CategoricalDistribution, FloatDistribution
    from optuna.trial import create_trial

    from drift.experiments.report.sweep_figures import study_figures
    from drift.experiments.report.sweeps import reference_trial, sweeps_data

    storage = f"journal:{tmp_path / 'j.journal'}"
    study = create_study(REPO / "sweeps" / "alpha_mix.yaml", storage, "drawn", "smoke", 0, TINY)
    trial = study.ask()  # the enqueued trial 0
    for name in ("alpha_low", "alpha_high"):
        trial.suggest_float(
            name, 0.3 if name == "alpha_low" else 0.7, 0.7 if name == "alpha_low" else 1.0
        )
    trial.suggest_categorical("count_low", [8, 16, 24, 32, 40])
    study.tell(trial, 0.5)
    spaces = {"alpha_low": FloatDistribution(0.3, 0.7), "alpha_high": FloatDistribution(0.7, 1.0),
              "count_low": CategoricalDistribution([8, 16, 24, 32, 40])}  # fmt: skip
    for k in range(6):
        params = {"alpha_low": 0.3 + 0.05 * k, "alpha_high": 0.95, "count_low": 8 * (1 + k % 5)}
        study.add_trial(create_trial(value=0.4 + 0.05 * k, params=params, distributions=spaces))
    data = sweeps_data([(storage, "drawn")], tmp_path)["studies"][0]
    assert reference_trial(data)["number"] == 0 and reference_trial(data)["value"] == 0.5
    made, notes = study_figures(data, tmp_path / "figures")
    assert [p.name for p in made] == [
        "sweeps_drawn_history.png", "sweeps_drawn_importance.png", "sweeps_drawn_slice.png"
    ]  # fmt: skip
    assert notes == [] and all(p.read_bytes()[:4] == b"\x89PNG" for p in made)


def test_sweep_report_bad_input_exit_2(tmp_path, capsys):
    from drift.cli.report import main as report_main

    storage = f"journal:{tmp_path / 'j.journal'}"
    create_study(REPO / "sweeps" / "alpha_mix.yaml", storage, "empty", "smoke", 0, TINY)
    out = ["--storage", storage, "--out", str(tmp_path / "reports")]
    assert run_cli(report_main, ["--sweeps", "nosuch", *out]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: no study 'nosuch'") and "empty" in err and "\n" not in err
    assert run_cli(report_main, ["--sweeps", "empty", *out]) == 2  # its trial 0 only waits
    err = capsys.readouterr().err.strip()
    assert "no complete trial" in err and "\n" not in err
    assert not (tmp_path / "reports" / "sweeps.md").exists()


def test_killed_trial_fails_and_is_retried(env):
    """A worker SIGKILLed in the middle of a (training) trial: the next worker marks it FAIL,
    re-queues its params (Optuna's RetryHeartbeatStaleTrialCallback) and completes the study."""
    storage = _create(env, "drift_temperature.yaml", "killed.journal", "killed")
    runs = env.root / "runs_killed"  # fresh: trial 0 trains, so it is long enough to be killed
    proc = _popen(_worker(env, storage, "killed", 1, runs), env.root / "killed0.log")
    deadline = time.monotonic() + WORKER_TIMEOUT_S
    victim = None
    while victim is None and time.monotonic() < deadline and proc.poll() is None:
        running = [t for t in _trials(storage, "killed") if t.state == TrialState.RUNNING]
        # "overrides" is set once every param is suggested: the kill lands inside the training
        victim = next((t for t in running if "overrides" in t.user_attrs), None)
        time.sleep(0.05)
    assert victim is not None, (env.root / "killed0.log").read_text()[-3000:]
    time.sleep(1.0)  # well inside the trial's training
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    stuck = {t.number: t.state for t in _trials(storage, "killed")}
    assert stuck[victim.number] == TrialState.RUNNING  # what a dead worker leaves behind

    # a new worker (here in this process) finds the dead worker's trial and completes the study
    splits = Splits(train=env.train, val=env.val, test=None)
    counts = run_worker(storage, "killed", 1, runs, progress=False, splits=splits)
    assert counts["complete"] == 1 and counts["running"] == 0
    trials = {t.number: t for t in _trials(storage, "killed")}
    assert trials[victim.number].state == TrialState.FAIL
    retries = [t for t in trials.values() if t.system_attrs.get("failed_trial") == victim.number]
    assert len(retries) == 1
    assert trials[victim.number].params == victim.params  # every param was stored before
    assert retries[0].params == victim.params and retries[0].state == TrialState.COMPLETE
    assert sum(t.state in FINISHED for t in trials.values()) == 1
    assert not [t for t in trials.values() if t.state == TrialState.RUNNING]


def test_objective_reads_val_only(env):
    """An inference trial predicts and scores the val cache; no test split is needed or read."""
    storage = _create(env, "alpha_mix.yaml", "val.journal", "val_only")
    splits = Splits(train=env.train, val=env.val, test=None)
    counts = run_worker(storage, "val_only", 1, env.runs, progress=False, splits=splits)
    assert counts["complete"] == 1
    trial = _trials(storage, "val_only")[0]
    trial_dir = study_dir(env.runs, "val_only") / f"trial_{trial.number}"
    predictions = load_predictions(trial_dir / "predictions" / "val.npz")
    val = SceneCache(env.val)
    assert [str(t) for t in predictions["tokens"]] == val.tokens
    assert predictions["proposals"].shape[1] == 48
    summary = json.loads((trial_dir / "scores" / "val" / "summary.json").read_text())
    assert summary["content_hash"] == val.content_hash
    assert summary["pdms"]["score"] == pytest.approx(trial.value)
    # per-scene PDMS reported for the WilcoxonPruner, step = the scene's index in the val cache
    assert sorted(trial.intermediate_values) == list(range(len(val)))
    with open(trial_dir / "scores" / "val" / "scores_pdms.csv") as handle:
        rows = list(csv.DictReader(handle))[:-1]  # the last row is the average
    assert [r["token"] for r in rows] == val.tokens
    reported = [trial.intermediate_values[i] for i in range(len(val))]
    assert reported == pytest.approx([float(r["score"]) for r in rows])
    assert not (study_dir(env.runs, "val_only") / "best").exists()  # no test split given


def test_pruner_and_sampler_by_kind(env):
    inference = _create(env, "alpha_mix.yaml", "kinds.journal", "kind_inference")
    study, spec = load_sweep(inference, "kind_inference")
    assert isinstance(study.pruner, optuna.pruners.WilcoxonPruner)
    assert study.pruner._p_threshold == pytest.approx(spec.space.pruning["p_threshold"])
    assert isinstance(study.sampler, optuna.samplers.TPESampler)
    assert spec.profile == "smoke" and list(spec.overrides) == TINY  # stored at create
    training = _create(env, "drift_temperature.yaml", "kinds.journal", "kind_training")
    assert isinstance(load_sweep(training, "kind_training")[0].pruner, optuna.pruners.NopPruner)


def test_chunks_keep_predecessors_and_cover_val(env):
    chunks = scene_chunks(env.val, 4, 0)
    cache = SceneCache(env.val)
    assert sorted(t for c in chunks for t in c) == sorted(cache.tokens)
    where = {t: i for i, c in enumerate(chunks) for t in c}
    for scene in cache:
        if scene.predecessor_token in where:
            assert where[scene.predecessor_token] == where[scene.token]
    assert chunks == scene_chunks(env.val, 4, 0)  # a fixed order for every trial


BAD_SPACES = {
    "unknown_type": "name: x\nkind: inference\nparams:\n  a: {type: normal, low: 0, high: 1}\n"
    "overrides: ['model.inference.alphas=[${a},0.9]']\n",
    "bad_key": "name: x\nkind: inference\nparams:\n  a: {type: float, low: 0.1, high: 0.9}\n"
    "overrides: ['model.inference.nope=${a}']\n",
    "training_key_in_inference": "name: x\nkind: inference\nparams:\n"
    "  a: {type: float, low: 0.1, high: 0.9}\noverrides: ['train.lr=${a}']\n",
    "unknown_placeholder": "name: x\nkind: training\nparams:\n  a: {type: float, low: 0.1, high: 0.9}\n"
    "overrides: ['train.lr=${b}']\n",
    "low_above_high": "name: x\nkind: training\nparams:\n  a: {type: float, low: 0.9, high: 0.1}\n"
    "overrides: ['train.lr=${a}']\n",
    "code_in_derived": "name: x\nkind: training\nparams:\n  a: {type: int, low: 1, high: 4}\n"
    "derived:\n  b: \"__import__('os').getpid()\"\noverrides: ['train.stage1_epochs=${b}']\n",
    "wrong_value_type": "name: x\nkind: training\nparams:\n  a: {type: float, low: 0.1, high: 0.9}\n"
    "overrides: ['train.batch_size=${a}']\n",
    "unused_param": "name: x\nkind: training\nparams:\n  a: {type: float, low: 0.1, high: 0.9}\n"
    "  b: {type: float, low: 0.1, high: 0.9}\noverrides: ['train.lr=${a}']\n",
    "not_yaml": "name: x\nkind: [training\n",
}


@pytest.mark.parametrize("case", [*BAD_SPACES, "missing_file"])
def test_bad_space_is_one_line_exit_2(case, tmp_path, capsys):
    space = tmp_path / "space.yaml"
    if case != "missing_file":
        space.write_text(BAD_SPACES[case])
    journal = tmp_path / "j.journal"
    argv = [
        "create",
        "--space",
        str(space),
        "--storage",
        f"journal:{journal}",
        "--profile",
        "smoke",
    ]
    assert run_cli(main, argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err, err
    if journal.exists():  # nothing was created
        assert not optuna.get_all_study_summaries(open_storage(f"journal:{journal}"))


def test_bad_override_and_unknown_study_exit_2(tmp_path, capsys):
    storage = f"journal:{tmp_path / 'j.journal'}"
    space = str(REPO / "sweeps" / "alpha_mix.yaml")
    create = ["create", "--space", space, "--storage", storage, "--profile", "smoke"]
    assert run_cli(main, [*create, "--set", "train.nope=1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "train.nope" in err and "\n" not in err
    assert (
        run_cli(main, ["run", "--storage", storage, "--study", "alpha_mix", "--trials", "1"]) == 2
    )
    assert "no journal file" in capsys.readouterr().err
    assert run_cli(main, create) == 0
    assert run_cli(main, create) == 2  # the study exists: it is created once
    assert "already exists" in capsys.readouterr().err
    assert run_cli(main, ["run", "--storage", storage, "--study", "nosuch", "--trials", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: no study 'nosuch'") and "alpha_mix" in err and "\n" not in err


def test_storage_kinds(tmp_path):
    journal = open_storage(f"journal:{tmp_path / 'a' / 'j.journal'}")
    assert isinstance(journal, optuna.storages.JournalStorage)
    assert isinstance(open_storage(str(tmp_path / "b.journal")), optuna.storages.JournalStorage)
    rdb = open_storage(f"sqlite:///{tmp_path / 'c.db'}")
    assert isinstance(rdb, optuna.storages.RDBStorage)
    assert rdb.get_heartbeat_interval() == HEARTBEAT_INTERVAL_S  # killed trials: heartbeat
    with pytest.raises(DriftError, match="unsupported scheme"):
        open_storage("redis://localhost")
    with pytest.raises(DriftError, match="no journal file"):
        load_sweep(f"journal:{tmp_path / 'none.journal'}", "x")
