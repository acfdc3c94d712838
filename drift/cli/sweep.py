"""drift-sweep: Optuna studies over sweeps/*.yaml search spaces (docs/sweeps.md).

  drift-sweep create --space sweeps/alpha_mix.yaml [--profile cpu] [--set KEY=VALUE]
  drift-sweep run --study alpha_mix --trials 40      (any number of workers on one study)
  drift-sweep best --study alpha_mix                 (the best trial by val, re-scored on test)
  drift-report --sweeps alpha_mix                    (reports/sweeps.{md,tex,csv} and figures)

The objective is the val split, never test. Storage: journal:PATH (default
journal:runs/sweeps/optuna.journal; one host) or an RDB URL (postgresql://… for many hosts,
sqlite:///…). --executor slurm|ray runs one SLURM job or Ray task per trial (docs/cluster.md).
"""

from __future__ import annotations

import argparse
import json
import sys

from drift.cli import (
    add_command,
    add_commands,
    add_data_dir,
    add_executor,
    add_no_progress,
    add_profile,
    add_set,
    executor_from_args,
    make_parser,
    run,
)

# = drift.experiments.sweep.study.DEFAULT_STORAGE
DEFAULT_STORAGE = "journal:runs/sweeps/optuna.journal"


def _storage(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--storage",
        default=DEFAULT_STORAGE,
        help="Optuna storage: journal:PATH, a journal file path, postgresql://... or sqlite:///...",
    )


def _scenes(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--runs", default="runs", help="runs directory (trials, best/)")
    add_data_dir(parser)
    parser.add_argument(
        "--workers", type=int, default=2, help="processes for a missing split build, at least 1"
    )
    parser.add_argument(
        "--train-scenes", default=None, help="train scene cache (default: the profile's)"
    )
    parser.add_argument(
        "--val-scenes", default=None, help="val scene cache: the objective (default: the profile's)"
    )
    parser.add_argument(
        "--test-scenes", default=None,
        help="test scene cache: the best trial's score (default: the profile's)",
    )  # fmt: skip
    add_no_progress(parser)


def build_parser() -> argparse.ArgumentParser:
    """drift-sweep and its subcommands."""
    parser = make_parser(
        "drift-sweep",
        __doc__,
        "drift-sweep create --space sweeps/alpha_mix.yaml --profile smoke",
    )
    commands = add_commands(parser)
    create = add_command(
        commands, "create", "create a study from a search space file (once per study)",
        "drift-sweep create --space sweeps/alpha_mix.yaml --profile smoke",
        description="Create an Optuna study from a search space file (sweeps/*.yaml, "
        "docs/sweeps.md): the space, the profile and the overrides are stored with the study, "
        "so every worker runs the same trials. Once per study.",
    )  # fmt: skip
    create.add_argument(
        "--space", required=True, help="search space YAML, e.g. sweeps/alpha_mix.yaml"
    )
    _storage(create)
    create.add_argument("--study", default=None, help="study name (default: the space's name)")
    add_profile(create)
    create.add_argument("--seed", type=int, default=0, help="TPE sampler seed")
    add_set(create, "every trial's training config", "train.stage2_epochs=4")
    worker = add_command(
        commands, "run", "join a study and run trials until it holds N finished",
        "drift-sweep run --study alpha_mix --trials 4",
        description="Join a study and run trials (train on train, score on val) until the "
        "study holds --trials finished ones; start any number of workers on one study (on one "
        "host with a journal; on many with PostgreSQL), or --executor slurm|ray for one job "
        "or task per trial. At the end the best trial is re-scored on test.",
        note="Needs the study of `drift-sweep create` first (drift-sweep create --help).",
    )  # fmt: skip
    _storage(worker)
    worker.add_argument("--study", required=True, help="study name (as created)")
    worker.add_argument("--trials", type=int, required=True,
                        help="finished trials the study should hold in total (all workers)")  # fmt: skip
    worker.add_argument("--no-best", action="store_true",
                        help="do not re-score the best trial on test at the end")  # fmt: skip
    # --executor slurm|ray: this process submits one job or task per trial and waits for them
    add_executor(worker, with_set=True)
    _scenes(worker)
    best = add_command(
        commands, "best", "the best trial (by val) re-scored on test",
        "drift-sweep best --study alpha_mix",
        description="The study's best trial by its val objective, re-scored on test (never "
        "chosen on test); written to <runs>/sweeps/<study>/best/summary.json.",
    )  # fmt: skip
    _storage(best)
    best.add_argument("--study", required=True, help="study name (as created)")
    best.add_argument("--json", action="store_true", help="print the whole summary.json")
    _scenes(best)
    return parser


def _splits(args: argparse.Namespace):  # noqa: ANN202
    """Explicit scene caches, or None (the study's profile splits, built when missing)."""
    given = (args.train_scenes, args.val_scenes, args.test_scenes)
    if not any(given):
        return None
    from pathlib import Path

    from drift.errors import DriftError
    from drift.experiments.runs import Splits

    if args.train_scenes is None or args.val_scenes is None:
        raise DriftError("--train-scenes and --val-scenes go together (and --test-scenes for best)")
    return Splits(
        train=Path(args.train_scenes),
        val=Path(args.val_scenes),
        test=Path(args.test_scenes) if args.test_scenes else None,
    )


def _run_on_executor(args: argparse.Namespace, splits, progress: bool) -> dict[str, int] | None:  # noqa: ANN001
    """drift-sweep run --executor slurm|ray: the splits here (built when missing), then one job
    or task per trial (drift/executors/trials.py); resources from the study's profile. None
    when the executor is local (this process is the worker)."""
    from drift.executors.trials import run_trials_on_executor
    from drift.experiments.sweep.study import load_sweep
    from drift.experiments.sweep.worker import default_splits

    sweep = load_sweep(args.storage, args.study)[1]
    executor = executor_from_args(args, profile=sweep.profile, only=True)
    if str(executor.kind) == "local":
        return None
    needed = ("train", "val") if args.no_best else ("train", "val", "test")
    splits = splits or default_splits(sweep, args.data_dir, args.workers, progress, needed)
    return run_trials_on_executor(executor, args.storage, args.study, args.trials, args.runs,
                                  splits, progress, best=not args.no_best)  # fmt: skip


def _print_best(summary: dict) -> None:
    metric = summary["metric"]
    test = summary["test"][metric]
    low, high = test["score_ci95"]
    print(
        f"study {summary['study']}: best trial {summary['trial']} val {metric} "
        f"{summary['val']['score']:.4f}; test {metric} {test['score']:.4f} "
        f"[{low:.4f}, {high:.4f}] on {test['scenes']} scenes"
    )
    print(f"params: {json.dumps(summary['params'], sort_keys=True)}")


def _check_outputs(args: argparse.Namespace) -> None:
    """Before any work: the journal and --runs can be written (one line, exit 2, if not).
    Neither is locked here: many workers share a study by design (per-trial locks and the
    best/ lock, drift/experiments/sweep/)."""
    from drift.data.outdir import check_output
    from drift.data.workers import check_workers
    from drift.experiments.sweep.study import journal_path

    journal = journal_path(args.storage)
    if journal is not None:
        check_output(journal, "file", "--storage")
    if args.command != "create":
        check_workers(args.workers)
        check_output(args.runs, "dir", "--runs")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from drift.experiments.sweep.study import create_study, load_sweep
    from drift.experiments.sweep.worker import best_on_test, best_summary_path, run_worker

    _check_outputs(args)
    if args.command == "create":
        study = create_study(
            args.space, args.storage, args.study, args.profile, args.seed, args.overrides
        )
        space = load_sweep(args.storage, study.study_name)[1].space
        print(
            f"created study {study.study_name} in {args.storage} ({space.kind}, "
            f"{len(space.params)} params, objective val {space.metric}); start workers with: "
            f"drift-sweep run --storage {args.storage} --study {study.study_name} --trials N"
        )
        return 0
    splits = _splits(args)
    progress = not args.no_progress
    counts = None
    if args.command == "run" and (args.executor or args.overrides):
        counts = _run_on_executor(args, splits, progress)  # None: executor.kind local
    if args.command == "run" and counts is None:
        counts = run_worker(
            args.storage, args.study, args.trials, args.runs, args.data_dir, progress,
            splits=splits, workers=args.workers, best=not args.no_best,
        )  # fmt: skip
    if args.command == "run":
        done = counts["complete"] + counts["pruned"]
        print(
            f"study {args.study}: {done} finished ({counts['complete']} complete, "
            f"{counts['pruned']} pruned), {counts['fail']} failed, {counts['running']} running"
        )
        path = best_summary_path(args.runs, args.study)
        if path.exists() and not args.no_best and counts["running"] == 0 and done >= args.trials:
            _print_best(json.loads(path.read_text()))
            print(f"best on test: {path}")
        return 0
    summary = best_on_test(
        args.storage, args.study, args.runs, args.data_dir, progress, splits, args.workers
    )
    if args.json:
        print(json.dumps(summary, indent=2, sort_keys=True))
    else:
        _print_best(summary)
        print(f"best on test: {best_summary_path(args.runs, args.study)}")
        print(f"report: drift-report --sweeps {args.study} --storage {args.storage} "
              f"--runs {args.runs}")  # fmt: skip
    return 0


def entry() -> None:
    sys.exit(run(main))


if __name__ == "__main__":
    entry()
