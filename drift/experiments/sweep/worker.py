"""A sweep worker: joins a study, runs trials (predict + score on val, chunked and pruned for the
inference kind) until the study holds N finished trials; the best trial re-scored on test."""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import optuna
from filelock import FileLock
from optuna.trial import TrialState

from drift.errors import DriftError
from drift.experiments.runs import Splits
from drift.experiments.sweep.gate import TrialGate, trial_lock_dir
from drift.experiments.sweep.study import (
    JOINED_ATTR,
    Sweep,
    journal_path,
    load_sweep,
    sampler_for,
    study_dir,
    trial_counts,
)


def scene_chunks(scenes_dir: Path, chunk: int, seed: int) -> list[list[str]]:
    """Val tokens in a fixed, seeded order, in chunks of about ``chunk`` scenes. A scene and its
    predecessor stay in one chunk, so chunked scores equal whole-split scores (EPDMS comfort)."""
    from drift.data.cache import SceneCache

    cache = SceneCache(scenes_dir)
    parent = {t: t for t in cache.tokens}

    def root(token: str) -> str:
        while parent[token] != token:
            parent[token] = parent[parent[token]]
            token = parent[token]
        return token

    for scene in cache:
        previous = scene.predecessor_token
        if previous and previous in parent:
            parent[root(scene.token)] = root(previous)
    groups: dict[str, list[str]] = {}
    for token in cache.tokens:
        groups.setdefault(root(token), []).append(token)
    ordered = list(groups.values())
    order = np.random.default_rng(seed).permutation(len(ordered))
    chunks: list[list[str]] = [[]]
    for i in order:
        if len(chunks[-1]) >= chunk:
            chunks.append([])
        chunks[-1].extend(ordered[i])
    return [c for c in chunks if c]


def score_val(
    trial: optuna.Trial | None,
    scenes_dir: Path,
    predictions_path: Path,
    out_dir: Path,
    metric: str,
    chunks: list[list[str]],
    prune: bool,
    progress: bool = True,
) -> dict[str, Any]:
    """Score chunk by chunk; per scene ``trial.report(score, step=scene index)`` and, for
    inference spaces, ``should_prune`` after each chunk (WilcoxonPruner). Returns the summary."""
    from tqdm import tqdm

    from drift.data.cache import SceneCache
    from drift.data.predictions import load_predictions
    from drift.scoring.evaluate import evaluate, write_scores

    cache = SceneCache(scenes_dir)
    index = {t: i for i, t in enumerate(cache.tokens)}
    predictions = load_predictions(predictions_path)
    poses = dict(zip((str(t) for t in predictions["tokens"]), predictions["poses"], strict=True))
    missing = [t for t in cache.tokens if t not in poses]
    if missing:
        raise DriftError(
            f"{predictions_path}: no prediction for {len(missing)} val scenes (first {missing[0]})"
        )
    rows: dict[str, dict] = {}
    bar = tqdm(total=len(index), desc=f"score val {metric}", unit="scene", disable=not progress)
    for k, chunk in enumerate(chunks):
        subset = {
            "tokens": np.asarray(chunk, dtype=str),
            "poses": np.stack([poses[t] for t in chunk]),
        }
        result = evaluate(scenes_dir, subset, (metric,), allow_missing=True, progress=False)
        wanted = set(chunk)
        for row in result[metric]:
            if row["token"] in wanted:
                rows[row["token"]] = row
                if trial is not None and prune:
                    trial.report(float(row["score"]), index[row["token"]])
        bar.update(len(chunk))
        if trial is not None and prune and k < len(chunks) - 1 and trial.should_prune():
            bar.close()
            partial = float(np.mean([r["score"] for r in rows.values()]))
            trial.set_user_attr(
                "val_partial", {"score": partial, "scenes": len(rows), "of": len(index)}
            )
            raise optuna.TrialPruned(
                f"val {metric} {partial:.4f} on {len(rows)} of {len(index)} scenes "
                "is significantly below the best trial (WilcoxonPruner)"
            )
    bar.close()
    meta = {
        "scenes_dir": str(scenes_dir), "split": cache.split, "content_hash": cache.content_hash,
        "predictions": str(predictions_path),
    }  # fmt: skip
    return write_scores(out_dir, {metric: [rows[t] for t in cache.tokens]}, meta)


def default_splits(
    sweep: Sweep, data_dir: str | None, workers: int, progress: bool, needed: tuple[str, ...]
) -> Splits:
    """The study's profile splits (built when missing from the data directory)."""
    from drift.experiments.runs import resolve_splits

    return resolve_splits(sweep.train_config(), data_dir, workers, progress, needed)


@contextmanager
def _quiet_experimental() -> Iterator[None]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        yield


def run_worker(
    storage: str,
    study_name: str,
    n_trials: int,
    runs: str | Path = "runs",
    data_dir: str | None = None,
    progress: bool = True,
    splits: Splits | None = None,
    workers: int = 2,
    best: bool = True,
    max_trials: int | None = None,
) -> dict[str, int]:
    """Join the study and run trials until it holds ``n_trials`` finished (complete or pruned)
    trials in total, counting every worker's. Returns the study's trial counts by state.
    ``max_trials``: this worker runs at most that many (1: a SLURM job or Ray task per trial,
    drift/executors/trials.py).

    The objective is the mean per-scene ``metric`` on the **val** split. Inference spaces train
    the base model once (shared, locked) and predict each trial with its overrides; training
    spaces train each trial's config. With ``best`` the last worker to finish re-scores the best
    trial on test (:func:`best_on_test`).
    """
    from drift.experiments.predict import predict_checkpoint
    from drift.experiments.runs import config_hash, ensure_trained
    from drift.train.rundir import git_sha

    if n_trials < 1:
        raise DriftError(f"--trials {n_trials}: need at least 1")
    study, sweep = load_sweep(storage, study_name)
    space = sweep.space
    needed = ("train", "val", "test") if best else ("train", "val")
    splits = splits or default_splits(sweep, data_dir, workers, progress, needed)
    val_dir = splits.get("val")
    out_root = study_dir(runs, study_name)
    prune = space.kind == "inference"
    chunks = scene_chunks(val_dir, int(space.pruning.get("chunk", 10**9)), sweep.seed)
    sha = git_sha()
    gate = TrialGate(
        study,
        trial_lock_dir(storage, runs, study_name),
        journal_path(storage) is not None,
        n_trials,
    )

    def objective(trial: optuna.Trial) -> float:
        gate.claim(trial)
        params = space.suggest(trial)
        cfg = sweep.train_config(params)
        overrides = space.render(params)
        trial.set_user_attr("overrides", overrides)
        trial.set_user_attr("config_hash", config_hash(cfg))
        trial.set_user_attr("git_sha", sha)
        run_dir = ensure_trained(cfg, runs, splits, progress)
        trial.set_user_attr("train_run", str(run_dir))
        trial_dir = out_root / f"trial_{trial.number}"
        predictions = trial_dir / "predictions" / "val.npz"
        predict_checkpoint(
            run_dir, val_dir, predictions, seed=int(cfg.seed),
            overrides=sweep.predict_overrides(params), progress=progress,
        )  # fmt: skip
        summary = score_val(
            trial, val_dir, predictions, trial_dir / "scores" / "val", space.metric, chunks,
            prune, progress,
        )  # fmt: skip
        trial.set_user_attr("val_summary", str(trial_dir / "scores" / "val" / "summary.json"))
        return float(summary[space.metric]["score"])

    with _quiet_experimental():
        try:
            if gate.enter():
                # the k-th worker to join draws with seed + k (under the gate: k is unique)
                joined = int(study.user_attrs.get(JOINED_ATTR, 0))
                study.set_user_attr(JOINED_ATTR, joined + 1)
                study.sampler = sampler_for(sweep, offset=joined)
                study.optimize(
                    objective, n_trials=max_trials, callbacks=[gate], gc_after_trial=True
                )
        finally:
            gate.close()
    counts = trial_counts(study)
    if (
        best
        and counts["complete"]
        and counts["running"] == 0
        and counts["complete"] + counts["pruned"] >= n_trials
    ):
        if splits.test is not None:
            best_on_test(storage, study_name, runs, splits=splits, progress=progress)
    return counts


# ---- the best trial on test --------------------------------------------------------------------
def best_summary_path(runs: str | Path, study_name: str) -> Path:
    return study_dir(runs, study_name) / "best" / "summary.json"


def best_on_test(
    storage: str,
    study_name: str,
    runs: str | Path = "runs",
    data_dir: str | None = None,
    progress: bool = True,
    splits: Splits | None = None,
    workers: int = 2,
) -> dict[str, Any]:
    """Re-score the study's best trial (by val) on the test split; writes and returns
    ``<runs>/sweeps/<study>/best/summary.json`` (params, val value, test summary). Reused when
    it is already there for the same best trial."""
    from drift.data.atomic import atomic_write_json
    from drift.experiments.predict import predict_checkpoint
    from drift.experiments.runs import ensure_trained, score_split
    from drift.train.rundir import git_sha

    study, sweep = load_sweep(storage, study_name)
    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    if not complete:
        raise DriftError(
            f"study {study_name!r} has no complete trial yet; run drift-sweep run --study {study_name}"
        )
    best = study.best_trial
    out = best_summary_path(runs, study_name)
    out.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(out.parent / ".lock")):
        if out.exists():
            done = json.loads(out.read_text())
            if done.get("trial") == best.number and done.get("study") == study_name:
                return done
        splits = splits or default_splits(sweep, data_dir, workers, progress, ("train", "test"))
        test_dir = splits.get("test")
        cfg = sweep.train_config(best.params)
        run_dir = ensure_trained(cfg, runs, splits, progress)
        predictions = out.parent / "predictions" / "test.npz"
        predict_checkpoint(
            run_dir, test_dir, predictions, seed=int(cfg.seed),
            overrides=sweep.predict_overrides(best.params), progress=progress,
        )  # fmt: skip
        test = score_split(test_dir, predictions, out.parent / "scores" / "test", progress)
        val_path = study_dir(runs, study_name) / f"trial_{best.number}" / "scores" / "val"
        val_path = val_path / "summary.json"
        val_summary = json.loads(val_path.read_text()) if val_path.exists() else None
        counts = trial_counts(study)
        summary = {
            "study": study_name,
            "storage": storage,
            "space": sweep.space.source,
            "kind": sweep.space.kind,
            "metric": sweep.space.metric,
            "profile": sweep.profile,
            "overrides": list(sweep.base_overrides()),
            "trial": best.number,
            "params": best.params,
            "trial_overrides": sweep.space.render(best.params),
            "val": {
                "split": "val",
                "scenes_dir": str(splits.get("val")) if splits.val is not None else None,
                "score": float(best.value),
                "summary": val_summary,
            },
            "test": test,
            "train_run": str(run_dir),
            "trials": {k: v for k, v in counts.items() if v},
            "git_sha": git_sha(),
        }
        atomic_write_json(out, summary)
    return summary
