"""drift-train: train a planner (both DRIFT stages, or the ego_mlp baseline) into a run directory.

Without --scenes the profile's train (and val) splits are used, built first when missing.
Rerunning the same command resumes a killed run from its last finished epoch.
"""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

from drift.cli import add_wait, run

if TYPE_CHECKING:
    from omegaconf import DictConfig


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="drift-train", description=__doc__)
    parser.add_argument("--profile", default="cpu", help="smoke, cpu or paper (default: cpu)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--out", required=True, help="run directory (resumes if it exists)")
    parser.add_argument("--scenes", default=None, help="train scene cache (default: the profile's)")
    parser.add_argument("--val-scenes", default=None, help="validation scene cache (optional)")
    parser.add_argument("--data-dir", default=None, help="default: $DRIFT_DATA or data/")
    parser.add_argument(
        "--workers", type=int, default=2, help="processes for a missing split build"
    )
    parser.add_argument("--no-progress", action="store_true")
    add_wait(parser)
    args = parser.parse_args(argv)

    from drift.config import load_config
    from drift.data.outdir import output
    from drift.data.workers import check_workers

    check_workers(args.workers)
    cfg = load_config(args.profile, args.overrides)
    # checked and locked before any data is built: one training per run directory
    with output(args.out, "dir", "drift-train", args.wait):
        return _train(args, cfg)


def _train(args: argparse.Namespace, cfg: DictConfig) -> int:
    scenes, val = args.scenes, args.val_scenes
    if scenes is None:
        from drift.data.build import data_root, ensure_splits

        paths = ensure_splits(cfg, data_root(args.data_dir, cfg.data.root), args.workers,
                              not args.no_progress)  # fmt: skip
        train_split = cfg.data.splits[0].split
        scenes = paths[train_split]
        val = val or paths.get("val")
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
