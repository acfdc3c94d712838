"""drift-report: the paper's tables (Markdown, LaTeX, CSV) and figures from run directories.

Reads only what drift-ablate wrote (<runs>/<experiment>/grid.json and its cells); cells not yet
done are listed as missing, never estimated.
"""

from __future__ import annotations

import argparse
import sys

from drift.cli import run


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="drift-report", description=__doc__)
    parser.add_argument("--runs", default="runs", help="run directory root (default: runs)")
    parser.add_argument("--out", default="reports", help="report folder (default: reports)")
    parser.add_argument("--experiment", action="append", default=[],
                        help="only these experiment folders under --runs (repeatable)")  # fmt: skip
    parser.add_argument("--no-figures", action="store_true")
    parser.add_argument("--wandb", action="store_true", help="also log the tables to wandb")
    parser.add_argument("--wandb-mode", default="offline", help="offline (default) or online")
    args = parser.parse_args(argv)

    from pathlib import Path

    from drift.errors import DriftError
    from drift.experiments.report import (
        build_report,
        build_sweep_report,
        find_experiments,
        log_wandb,
    )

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
    sweeps = [] if args.experiment else build_sweep_report(args.runs, args.out)
    if not found and not sweeps:
        raise DriftError(
            f"{args.runs}: no experiment folders (grid.json) and no finished sweeps; run "
            "drift-ablate or drift-sweep first"
        )
    written: list[Path] = list(sweeps)
    for experiment in found:
        written += build_report(experiment, args.out, figures=not args.no_figures)
    for path in written:
        print(f"wrote {path}")
    if args.wandb:
        log_wandb(written, mode=args.wandb_mode)
    return 0


def entry() -> None:
    sys.exit(run(main))


if __name__ == "__main__":
    entry()
