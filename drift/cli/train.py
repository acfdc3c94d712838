"""drift-train: train a planner (both DRIFT stages, or the ego_mlp baseline) into a run directory.

Without --scenes the profile's train (and val) splits are used, built first when missing.
Rerunning the same command resumes a killed run from its last finished epoch.
"""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

from drift.cli import (
    add_data_dir,
    add_no_progress,
    add_profile,
    add_set,
    add_wait,
    make_parser,
    run,
)

if TYPE_CHECKING:
    from omegaconf import DictConfig


def build_parser() -> argparse.ArgumentParser:
    """drift-train's arguments (tests/test_cli_help.py reads them; nothing heavy imported)."""
    parser = make_parser(
        "drift-train",
        __doc__,
        [
            "drift-train --profile smoke --out runs/smoke/drift/seed_0",
            "drift-train --profile cpu --scenes data/synth/train --val-scenes data/synth/val "
            "--out runs/ego_mlp/seed_0 --set model.planner=ego_mlp",
        ],
        note="The first example builds the smoke profile's splits when missing (a few minutes "
        "on 2 cores), the second needs the cpu splits (drift-data prepare). The run directory "
        "gets config.yaml, data.json, metrics.csv and checkpoints/model.pt.",
    )
    add_profile(parser)
    add_set(parser, "the training config")
    parser.add_argument("--out", required=True, help="run directory (resumes if it exists)")
    parser.add_argument(
        "--scenes", default=None,
        help="train scene cache (default: the profile's train split, built when missing); a "
        "val or test split here gets a warning",
    )  # fmt: skip
    parser.add_argument(
        "--val-scenes", default=None,
        help="validation scene cache (default: the profile's val split without --scenes, "
        "else none)",
    )  # fmt: skip
    add_data_dir(parser)
    parser.add_argument(
        "--workers", type=int, default=2, help="processes for a missing split build, at least 1"
    )
    add_no_progress(parser)
    add_wait(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    from drift.config import load_config
    from drift.data.outdir import output
    from drift.data.workers import check_workers

    check_workers(args.workers)
    if args.scenes is not None:
        from drift.train.rundir import data_record

        # a missing or broken scene cache is one line before the config, which imports torch
        # (its components are validated against their classes: seconds on 2 cores; issue 15)
        data_record(args.scenes, args.val_scenes)
    cfg = load_config(args.profile, args.overrides)
    # checked and locked before any data is built: one training per run directory
    with output(args.out, "dir", "drift-train", args.wait):
        return _train(args, cfg)


def _train(args: argparse.Namespace, cfg: DictConfig) -> int:
    scenes, val = args.scenes, args.val_scenes
    if scenes is None:
        from drift.experiments.splits import data_root, ensure_splits

        paths = ensure_splits(cfg, data_root(args.data_dir, cfg.data.root), args.workers,
                              not args.no_progress)  # fmt: skip
        train_split = cfg.data.splits[0].split
        scenes = paths[train_split]
        val = val or paths.get("val")
    from drift.train.rundir import check_run_dir, data_record

    # the scene caches and the run directory checked before Lightning is imported (~13 s on
    # 2 cores): a missing cache or another run's --out is one line at once (issue 15)
    check_run_dir(args.out, cfg, data_record(scenes, val))
    from drift.train.run import TrainingInterrupted, train

    try:
        model = train(cfg, args.out, scenes, val, progress=not args.no_progress)
    except TrainingInterrupted as exc:  # its own line (stage, epoch), exit 130 / 143
        print(exc, file=sys.stderr)
        return exc.exit_code
    print(f"{args.out}: trained, final weights {model}")
    return 0


def entry() -> None:
    sys.exit(run(main))


if __name__ == "__main__":
    entry()
