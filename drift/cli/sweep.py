"""drift-sweep: Optuna studies over sweeps/*.yaml search spaces (docs/sweeps.md).

  drift-sweep create --space sweeps/alpha_mix.yaml [--profile cpu] [--set KEY=VALUE]
  drift-sweep run --study alpha_mix --trials 40      (any number of workers on one study)
  drift-sweep best --study alpha_mix                 (the best trial by val, re-scored on test)

The objective is the val split, never test. Storage: journal:PATH (default
journal:runs/sweeps/optuna.journal; one host or NFS) or an RDB URL (postgresql://…, sqlite:///…).
"""

from __future__ import annotations

import argparse
import json
import sys

from drift.cli import run

DEFAULT_STORAGE = "journal:runs/sweeps/optuna.journal"  # = drift.experiments.sweep.DEFAULT_STORAGE


def _storage(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--storage",
        default=DEFAULT_STORAGE,
        help=f"journal:PATH, a journal path, postgresql://… or sqlite:///… (default: {DEFAULT_STORAGE})",
    )


def _scenes(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--runs", default="runs", help="runs directory (default: runs)")
    parser.add_argument("--data-dir", default=None, help="default: $DRIFT_DATA or data/")
    parser.add_argument(
        "--workers", type=int, default=2, help="processes for a missing split build (≥ 1)"
    )
    parser.add_argument(
        "--train-scenes", default=None, help="train scene cache (default: the profile's)"
    )
    parser.add_argument("--val-scenes", default=None, help="val scene cache: the objective")
    parser.add_argument(
        "--test-scenes", default=None, help="test scene cache: the best trial's score"
    )
    parser.add_argument("--no-progress", action="store_true")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="drift-sweep", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    commands = parser.add_subparsers(dest="command", required=True)
    create = commands.add_parser("create", help="create a study from a space file (once)")
    create.add_argument(
        "--space", required=True, help="search space YAML, e.g. sweeps/alpha_mix.yaml"
    )
    _storage(create)
    create.add_argument("--study", default=None, help="study name (default: the space's name)")
    create.add_argument("--profile", default="cpu", help="smoke, cpu or paper (default: cpu)")
    create.add_argument("--seed", type=int, default=0, help="TPE seed (default: 0)")
    create.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="config override of every trial's training config")  # fmt: skip
    worker = commands.add_parser("run", help="join a study and run trials until it has N finished")
    _storage(worker)
    worker.add_argument("--study", required=True)
    worker.add_argument("--trials", type=int, required=True,
                        help="finished trials the study should hold in total (all workers)")  # fmt: skip
    worker.add_argument("--no-best", action="store_true",
                        help="do not re-score the best trial on test at the end")  # fmt: skip
    _scenes(worker)
    best = commands.add_parser("best", help="the best trial (by val) re-scored on test")
    _storage(best)
    best.add_argument("--study", required=True)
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
    best/ lock, drift/experiments/sweep.py)."""
    from drift.data.outdir import check_output
    from drift.data.workers import check_workers
    from drift.experiments.sweep import journal_path

    journal = journal_path(args.storage)
    if journal is not None:
        check_output(journal, "file", "--storage")
    if args.command != "create":
        check_workers(args.workers)
        check_output(args.runs, "dir", "--runs")


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from drift.experiments import sweep

    _check_outputs(args)
    if args.command == "create":
        study = sweep.create_study(
            args.space, args.storage, args.study, args.profile, args.seed, args.overrides
        )
        space = sweep.load_sweep(args.storage, study.study_name)[1].space
        print(
            f"created study {study.study_name} in {args.storage} ({space.kind}, "
            f"{len(space.params)} params, objective val {space.metric}); start workers with: "
            f"drift-sweep run --storage {args.storage} --study {study.study_name} --trials N"
        )
        return 0
    splits = _splits(args)
    progress = not args.no_progress
    if args.command == "run":
        counts = sweep.run_worker(
            args.storage, args.study, args.trials, args.runs, args.data_dir, progress,
            splits=splits, workers=args.workers, best=not args.no_best,
        )  # fmt: skip
        done = counts["complete"] + counts["pruned"]
        print(
            f"study {args.study}: {done} finished ({counts['complete']} complete, "
            f"{counts['pruned']} pruned), {counts['fail']} failed, {counts['running']} running"
        )
        path = sweep.best_summary_path(args.runs, args.study)
        if path.exists() and not args.no_best and counts["running"] == 0 and done >= args.trials:
            _print_best(json.loads(path.read_text()))
            print(f"best on test: {path}")
        return 0
    summary = sweep.best_on_test(
        args.storage, args.study, args.runs, args.data_dir, progress, splits, args.workers
    )
    if args.json:
        print(json.dumps(summary, indent=2, sort_keys=True))
    else:
        _print_best(summary)
        print(f"best on test: {sweep.best_summary_path(args.runs, args.study)}")
    return 0


def entry() -> None:
    sys.exit(run(main))


if __name__ == "__main__":
    entry()
