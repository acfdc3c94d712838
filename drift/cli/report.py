"""drift-report: the paper's tables (Markdown, LaTeX, CSV) and figures from run directories.

Reads only what drift-ablate wrote (<runs>/<experiment>/grid.json and its cells); cells not yet
done are listed as missing, never estimated. ``--bench FILE.json [...]`` renders drift-bench
latency / train-throughput files instead (<out>/latency_bench-<profile>.{md,tex,csv}); without
it, <runs>/bench/*.json are rendered along with the experiments. Each experiment's per-scene
scores go to <out>/data/<experiment>.json.xz first and its tables are built from that file;
``--from-data <out>/data`` rebuilds them from those files alone, byte for byte.
``--sweeps STUDY [...]`` reports drift-sweep's Optuna studies from ``--storage`` instead
(<out>/sweeps.{md,tex,csv}, <out>/data/sweeps.json.xz, figures; docs/sweeps.md); without it,
the studies that drift-sweep best has scored under <runs>/sweeps are reported with the rest.
``--wandb`` also logs every table written, with any of these, to one wandb run in
<wandb-dir>/wandb/offline-run-*/ (default <runs>/wandb/; offline: ``wandb sync`` uploads it).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from drift.cli import add_wait, make_parser, run
from drift.cli.sweep import DEFAULT_STORAGE


def build_parser() -> argparse.ArgumentParser:
    """drift-report's arguments."""
    parser = make_parser(
        "drift-report",
        __doc__,
        [
            "drift-report --runs runs --out reports",
            "drift-report --from-data reports/data --out reports",
            "drift-report --sweeps alpha_mix drift_temperature --out reports",
        ],
    )
    parser.add_argument("--runs", default="runs", help="run directory root")
    parser.add_argument("--out", default="reports", help="report folder")
    parser.add_argument("--experiment", action="append", default=[],
                        help="only these experiment folders under --runs (repeatable)")  # fmt: skip
    parser.add_argument("--bench", nargs="+", default=[], metavar="FILE.json",
                        help="drift-bench latency / train-throughput JSON files: only these")  # fmt: skip
    parser.add_argument("--from-data", nargs="+", default=[], metavar="PATH",
                        help="rebuild the tables from report data files (<out>/data/*.json.xz, "
                             "or a folder of them) alone, without the runs")  # fmt: skip
    parser.add_argument("--sweeps", nargs="+", default=[], metavar="STUDY",
                        help="drift-sweep studies in --storage: only these (docs/sweeps.md)")  # fmt: skip
    parser.add_argument("--storage", default=DEFAULT_STORAGE,
                        help="the Optuna storage of --sweeps (as drift-sweep's --storage)")  # fmt: skip
    parser.add_argument("--no-figures", action="store_true", help="tables only, no figures")
    parser.add_argument("--wandb", action="store_true",
                        help="also log the tables written to one wandb run")  # fmt: skip
    parser.add_argument("--wandb-mode", default="offline", choices=("offline", "online"),
                        help="wandb mode (offline: nothing leaves the machine)")  # fmt: skip
    parser.add_argument("--wandb-dir", default=None, metavar="DIR",
                        help="the wandb run goes to DIR/wandb/ (default: --runs)")  # fmt: skip
    add_wait(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    from drift.data.outdir import output

    if args.wandb:  # before any table is written: without the extra, one line
        from drift.experiments.report.tracking import require_wandb

        require_wandb()
    # checked and locked first: a read-only --out is one line, two reports never interleave
    with output(args.out, "dir", "drift-report", args.wait):
        written = _report(args)
        if args.wandb:
            from drift.experiments.report.tracking import log_wandb

            folder = log_wandb(written, args.wandb_dir or args.runs, mode=args.wandb_mode)
            print(f"wrote {folder} (wandb, {args.wandb_mode})")
    return 0


def _report(args: argparse.Namespace) -> list[Path]:
    """Write the report that the arguments ask for; returns the files written."""
    from drift.errors import DriftError
    from drift.experiments.report.bench import build_bench_report, find_bench
    from drift.experiments.report.build import build_report, find_experiments
    from drift.experiments.report.sweeps import build_sweeps_report, studies_with_best

    if args.from_data:
        if args.bench or args.experiment or args.sweeps:
            raise DriftError(
                "--from-data rebuilds from data files alone: drop --bench / --experiment / --sweeps"
            )
        from drift.experiments.report.build import build_report_from_data
        from drift.experiments.report.report_data import find_experiment_data
        from drift.experiments.report.sweeps import build_sweeps_report_from_data, read_sweeps_data

        files, written = [], []
        for item in args.from_data:
            found_data = find_experiment_data(item) if Path(item).is_dir() else [Path(item)]
            if not found_data:
                raise DriftError(f"{item}: no report data files (*.json.xz) in this folder")
            files += found_data
        for data_path in files:
            sweeps = read_sweeps_data(data_path)
            rebuilt = (
                build_report_from_data(data_path, args.out)
                if sweeps is None
                else build_sweeps_report_from_data(sweeps, args.out)
            )
            for path in rebuilt:
                print(f"wrote {path}")
            written += rebuilt
        return written
    if args.sweeps:
        if args.bench or args.experiment:
            raise DriftError("--sweeps reports Optuna studies only: drop --bench / --experiment")
        studies = [(args.storage, name) for name in dict.fromkeys(args.sweeps)]
        written = build_sweeps_report(studies, args.out, args.runs, not args.no_figures)
        for path in written:
            print(f"wrote {path}")
        return written
    if args.bench:
        if args.experiment:
            raise DriftError("--bench and --experiment: give one of them")
        written = build_bench_report(args.bench, args.out)
        for path in written:
            print(f"wrote {path}")
        return written
    found = find_experiments(args.runs)
    if args.experiment:
        wanted = set(args.experiment)
        unknown = sorted(wanted - {p.name for p in found})
        if unknown:
            raise DriftError(
                f"no experiment {', '.join(unknown)} under {args.runs}; found: "
                f"{', '.join(p.name for p in found) or '(none)'}"
            )
        found = [p for p in found if p.name in wanted]
    scored = [] if args.experiment else studies_with_best(args.runs)
    sweeps = build_sweeps_report(scored, args.out, args.runs, not args.no_figures) if scored else []
    bench_files = [] if args.experiment else find_bench(args.runs)
    bench = build_bench_report(bench_files, args.out) if bench_files else []
    if not found and not sweeps and not bench:
        raise DriftError(
            f"{args.runs}: no experiment folders (grid.json), no finished sweeps and no "
            "bench/*.json; run drift-ablate, drift-sweep or drift-bench latency first"
        )
    written: list[Path] = [*sweeps, *bench]
    for experiment in found:
        written += build_report(experiment, args.out, figures=not args.no_figures)
    for path in written:
        print(f"wrote {path}")
    return written


def entry() -> None:
    sys.exit(run(main))


if __name__ == "__main__":
    entry()
