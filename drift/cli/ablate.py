"""drift-ablate: train and score every cell of a grid (ablations/*.yaml), then write its report.

Cells already done (their summary.json exists) are skipped; a killed run resumes where it
stopped. --jobs N runs N worker processes on this host; --executor slurm or ray runs each cell
as a SLURM job or a Ray task (docs/cluster.md).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from drift.cli import (
    add_data_dir,
    add_executor,
    add_no_progress,
    add_profile,
    add_set,
    executor_from_args,
    make_parser,
    run,
)


def parse_seeds(text: str) -> list[int]:
    from drift.errors import ConfigError

    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise ConfigError(f"--seeds {text!r}: a comma list of integers, e.g. 0,1,2") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise ConfigError(f"--seeds {text!r}: distinct non-negative integers, e.g. 0,1,2")
    return seeds


def build_parser() -> argparse.ArgumentParser:
    """drift-ablate's arguments."""
    parser = make_parser(
        "drift-ablate",
        __doc__,
        [
            "drift-ablate --grid component_table --profile smoke",
            "drift-ablate --grid main_table --seeds 0,1,2 --runs runs --reports reports",
            "drift-ablate --grid component_table --profile paper --executor slurm "
            "--set executor.slurm.partition=gpu",
            "drift-ablate --grid component_table --profile paper --status",
        ],
        note="The first is CI size (a few minutes; builds the smoke splits when missing); the "
        "grids are the files of ablations/.",
    )
    parser.add_argument("--grid", required=True, help="grid name (ablations/NAME.yaml) or path")
    add_profile(parser)
    parser.add_argument("--seeds", default="0", help="training seeds, comma list")
    parser.add_argument("--runs", default="runs", help="run directory root")
    parser.add_argument("--reports", default="reports", help="report folder")
    add_set(parser, "every cell's config", "train.stage2_epochs=10")
    add_data_dir(parser)
    for split in ("train", "val", "test"):
        parser.add_argument(f"--{split}-scenes", default=None,
                            help=f"explicit {split} scene cache instead of the profile's")  # fmt: skip
    parser.add_argument(
        "--workers", type=int, default=2, help="processes for a missing split build, at least 1"
    )
    parser.add_argument("--jobs", type=int, default=None,
                        help="worker processes on this run directory (default: 2 on a CPU "
                        "machine with 2+ cores, 1 on a GPU); --executor local only")  # fmt: skip
    add_executor(parser)
    parser.add_argument("--status", action="store_true",
                        help="list the grid's cells, done or not, and their last job; run nothing")  # fmt: skip
    parser.add_argument("--no-report", action="store_true", help="run the cells only")
    add_no_progress(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    from drift.config import load_config
    from drift.data.outdir import OutputLock, check_output
    from drift.data.workers import check_workers
    from drift.errors import ConfigError
    from drift.experiments.grid.grid import load_grid
    from drift.experiments.grid.jobs import default_jobs, run_grid_jobs
    from drift.experiments.report.build import build_report
    from drift.experiments.runs import Splits, resolve_splits

    check_workers(args.workers)
    # --runs is shared on purpose (each cell has its own lock, drift/experiments/grid/ablate.py):
    # checked here, not locked; the report folder is locked only while the report is written
    check_output(args.runs, "dir", "--runs")
    if not args.no_report:
        check_output(args.reports, "dir", "--reports")
    grid = load_grid(args.grid)
    seeds = parse_seeds(args.seeds)
    # executor.* settings choose where cells run, never what they compute: kept out of the
    # grid's recorded overrides (grid.json, the report), as out of config hashes
    overrides = [o for o in args.overrides if not o.strip().startswith("executor.")]
    if args.status:
        return print_status(grid, args.profile, seeds, overrides, Path(args.runs))
    explicit = {s: getattr(args, f"{s}_scenes") for s in ("train", "val", "test")}
    splits = None
    if explicit["train"] or explicit["test"]:
        if not explicit["train"] or not explicit[grid.split]:
            raise ConfigError(
                f"--train-scenes and --{grid.split}-scenes go together (grid {grid.name} scores "
                f"on {grid.split}); or pass none to use the profile's splits"
            )
        from drift.data.cache import SceneCache

        # a missing cache is one line here, before the config (it imports torch) and the grid
        # workers, not one failure per worker a minute later (issue 15)
        for path in explicit.values():
            if path:
                SceneCache(path)
        splits = Splits(*(Path(p) if p else None for p in explicit.values()))
    cfg = load_config(args.profile, overrides)
    executor = executor_from_args(args)
    if splits is None:
        needed = ("train", grid.split)  # the grid's scoring split; val only when it scores val
        splits = resolve_splits(cfg, args.data_dir, args.workers, not args.no_progress, needed)
    if str(executor.kind) != "local":
        if args.jobs is not None:
            raise ConfigError(f"--jobs goes with --executor local; {executor.kind} runs one "
                              "job or task per cell (resources: executor.*)")  # fmt: skip
        from drift.executors.cells import run_grid_on_executor

        experiment = run_grid_on_executor(executor, grid, args.profile, seeds, args.runs,
                                          splits, overrides, progress=not args.no_progress)  # fmt: skip
    else:
        jobs = default_jobs() if args.jobs is None else args.jobs
        if jobs < 1:
            raise ConfigError(f"--jobs {jobs}: at least 1")
        experiment = run_grid_jobs(grid, args.profile, seeds, args.runs, splits, overrides,
                                   jobs, progress=not args.no_progress)  # fmt: skip
    print(f"{experiment}: every cell of grid {grid.name} done")
    if not args.no_report:
        # wait, not refuse: drift-ablate processes sharing a grid finish together and each
        # writes the same report; one after the other (drift-report takes the same lock)
        with OutputLock(args.reports, "drift-ablate", wait=True, flag="--reports"):
            written = build_report(experiment, args.reports)
        for path in written:
            print(f"wrote {path}")
    return 0


def print_status(grid, profile: str, seeds: list[int], overrides: list[str], runs: Path) -> int:  # noqa: ANN001
    """drift-ablate --status: one line per cell and seed (drift/executors/cells.py)."""
    from drift.executors.cells import grid_status
    from drift.experiments.grid.ablate import experiment_name, plan_tasks

    experiment_dir = runs / experiment_name(grid, profile)
    rows = grid_status(experiment_dir, plan_tasks(grid, profile, seeds, overrides, experiment_dir))
    width = max(len(r["cell"]) for r in rows)
    print(f"{experiment_dir}: {sum(r['state'] == 'done' for r in rows)} of {len(rows)} cells done")
    for r in rows:
        job = f"{r['executor']} job {r['job_id']} (attempt {r['attempt']})" if r["job_id"] else ""
        log = f"  log {r['log']}" if r["log"] and r["state"] != "done" else ""
        print(f"  {r['cell']:<{width}}  seed {r['seed']}  {r['state']:<9}  {job}{log}".rstrip())
    return 0


def entry() -> None:
    sys.exit(run(main))


if __name__ == "__main__":
    entry()
