"""drift-data: build, inspect, draw and verify scene caches."""

from __future__ import annotations

import argparse
import sys

from drift.cli import run


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="drift-data", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    build = sub.add_parser("build", help="build one split of a source into a scene cache")
    build.add_argument("--source", default="synth", help="registered source (default: synth)")
    build.add_argument("--split", required=True, help="train, val or test")
    build.add_argument("--scenes", type=int, required=True, help="number of scenes")
    build.add_argument("--seed", type=int, default=0, help="split seed: demand, sampling, tokens")
    build.add_argument("--out", required=True, help="cache directory (resumes if interrupted)")
    build.add_argument("--workers", type=int, default=1, help="parallel shard builders (processes)")
    build.add_argument(
        "--profile", default="cpu", help="profile giving image size and source config"
    )
    build.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    build.add_argument("--no-progress", action="store_true")

    prepare = sub.add_parser(
        "prepare", help="build every split the profile needs into the data dir"
    )
    prepare.add_argument("--profile", default="cpu")
    prepare.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE"
    )
    prepare.add_argument("--data-dir", default=None, help="default: $DRIFT_DATA or data/")
    prepare.add_argument("--workers", type=int, default=2)
    prepare.add_argument("--no-progress", action="store_true")

    info = sub.add_parser("info", help="counts, command distribution, speed histogram")
    info.add_argument("cache")

    show = sub.add_parser("show", help="BEV map beside the 4 camera frames of one scene, as PNG")
    show.add_argument("cache")
    show.add_argument("--token", default=None, help="scene token (default: the first scene)")
    show.add_argument("--out", required=True)

    verify = sub.add_parser("verify", help="check every file of a cache against its sha256")
    verify.add_argument("cache")

    prior = sub.add_parser(
        "prior",
        help="unconditional prior: per scene, 32 diverse experts of other scenes that stay "
        "inside its drivable area (paper §IV-A), stored as DIR/prior.npz",
    )
    prior.add_argument("--scenes", required=True, help="scene cache to compute the prior for")
    prior.add_argument(
        "--pool", default=None, help="cache of candidate experts (default: --scenes; use train)"
    )
    prior.add_argument("--workers", type=int, default=1, help="processes (scenes split by map)")
    prior.add_argument("--seed", type=int, default=0, help="candidate subsets and FPS starts")
    prior.add_argument("--png", default=None, help="also draw one scene's set over its BEV map")
    prior.add_argument("--token", default=None, help="scene of --png (default: the first)")
    prior.add_argument("--no-progress", action="store_true")

    stats = sub.add_parser(
        "curation-stats",
        help="human failures and CV PDMS of an uncurated cache (choose thresholds on val)",
    )
    stats.add_argument("cache")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "build":
        from omegaconf import OmegaConf

        from drift.config import load_config
        from drift.data.build import annotation_hook, build_cache

        cfg = load_config(args.profile, [f"data.source={args.source}", *args.overrides])
        source_config = OmegaConf.to_container(cfg.data[cfg.data.source], resolve=True)
        annotate, annotate_config = annotation_hook(cfg, args.split)
        manifest = build_cache(
            cfg.data.source, args.split, args.scenes, args.seed, args.out, cfg.data.image_width,
            source_config, args.workers, not args.no_progress, annotate, annotate_config,
        )  # fmt: skip
        print(f"{args.out}: {manifest['count']} scenes, content hash {manifest['content_hash']}")
    elif args.command == "prepare":
        from drift.config import load_config
        from drift.data.build import data_root, ensure_splits

        cfg = load_config(args.profile, args.overrides)
        root = data_root(args.data_dir, cfg.data.root)
        for split, path in ensure_splits(cfg, root, args.workers, not args.no_progress).items():
            print(f"{split}: {path}")
    elif args.command == "info":
        from drift.data.info import cache_info

        print(cache_info(args.cache))
    elif args.command == "show":
        from drift.data.show import show_scene

        print(show_scene(args.cache, args.token, args.out))
    elif args.command == "prior":
        from drift.data.prior import draw_prior, ensure_prior, load_prior

        ensure_prior(
            args.scenes, args.pool, seed=args.seed, workers=args.workers,
            progress=not args.no_progress,
        )  # fmt: skip
        print(load_prior(args.scenes).summary())
        if args.png:
            print(draw_prior(args.scenes, args.token, args.png))
    elif args.command == "curation-stats":
        from drift.scoring.curation import curation_stats

        print(curation_stats(args.cache))
    elif args.command == "verify":
        from drift.data.cache import SceneCache
        from drift.errors import CacheError

        problems = SceneCache(args.cache).verify()
        if problems:
            raise CacheError(f"{len(problems)} problem(s): " + "; ".join(problems))
        print(f"{args.cache}: all files match the manifest")
    return 0


def entry() -> None:
    sys.exit(run(main))


if __name__ == "__main__":
    entry()
