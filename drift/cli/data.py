"""drift-data: build, inspect, draw and verify scene caches."""

from __future__ import annotations

import argparse
import sys

from drift.cli import add_wait, run


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="drift-data", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    build = sub.add_parser("build", help="build one split of a source into a scene cache")
    build.add_argument("--source", default="synth", help="registered source (default: synth)")
    build.add_argument("--split", required=True, help="train, val, test; navsim: navtest, …")
    build.add_argument(
        "--scenes", type=int, default=None, help="number of scenes (navsim: the filter decides)"
    )
    build.add_argument("--seed", type=int, default=0, help="split seed: demand, sampling, tokens")
    build.add_argument("--out", required=True, help="cache directory (resumes if interrupted)")
    build.add_argument("--workers", type=int, default=1, help="parallel shard builders (≥ 1)")
    build.add_argument(
        "--profile", default="cpu", help="profile giving image size and source config"
    )
    build.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    build.add_argument("--no-progress", action="store_true")
    add_wait(build)
    navsim = build.add_argument_group("navsim source (README: Real NAVSIM data)")
    navsim.add_argument("--openscene-root", help="OPENSCENE_DATA_ROOT: navsim_logs/, sensor_blobs/")
    navsim.add_argument("--maps-root", help="NUPLAN_MAPS_ROOT: nuplan-maps-v1.0.json and the GPKGs")
    navsim.add_argument("--sensor-root", help="default: OPENSCENE_ROOT/sensor_blobs")
    navsim.add_argument("--filter", help="NAVSIM scene-filter YAML of the split (navtest.yaml)")

    export = sub.add_parser(
        "export-navsim",
        help="write a scene cache in NAVSIM's formats: log pickles, GPKG maps, JPEGs, filter",
    )
    export.add_argument("--scenes", required=True, help="scene cache directory")
    export.add_argument("--out", required=True, help="directory (OPENSCENE_DATA_ROOT layout)")
    export.add_argument(
        "--data-split", default=None, help="navsim_logs/<this>/ (default: the cache's split)"
    )
    export.add_argument(
        "--map-alias",
        action="append",
        default=[],
        metavar="NETWORK=LOCATION",
        help="write a network's map under another of the four nuPlan locations, the only maps "
        "nuPlan and NAVSIM open (default: DRT=us-nv-las-vegas-strip, bs3d=us-ma-boston, "
        "fkk_in=us-pa-pittsburgh-hazelwood, A10KW=sg-one-north)",
    )
    export.add_argument("--no-progress", action="store_true")
    add_wait(export)

    prepare = sub.add_parser(
        "prepare", help="build every split the profile needs into the data dir"
    )
    prepare.add_argument("--profile", default="cpu")
    prepare.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE"
    )
    prepare.add_argument("--data-dir", default=None, help="default: $DRIFT_DATA or data/")
    prepare.add_argument("--workers", type=int, default=2, help="parallel shard builders (≥ 1)")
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
    prior.add_argument("--workers", type=int, default=1, help="processes, ≥ 1 (scenes by map)")
    prior.add_argument("--seed", type=int, default=0, help="candidate subsets and FPS starts")
    prior.add_argument("--png", default=None, help="also draw one scene's set over its BEV map")
    prior.add_argument("--token", default=None, help="scene of --png (default: the first)")
    prior.add_argument("--no-progress", action="store_true")
    add_wait(prior)

    stats = sub.add_parser(
        "curation-stats",
        help="human failures and CV PDMS of an uncurated cache (choose thresholds on val)",
    )
    stats.add_argument("cache")
    return parser


def _pair(text: str, flag: str) -> tuple[str, str]:
    from drift.errors import DriftError

    key, sep, value = text.partition("=")
    if not sep or not key or not value:
        raise DriftError(f"{flag} {text!r}: expected NAME=VALUE")
    return key, value


def _navsim_overrides(args: argparse.Namespace) -> list[str]:
    """The navsim flags as config overrides (data.navsim.*)."""
    out = []
    for flag, key in (
        ("openscene_root", "openscene_root"),
        ("maps_root", "maps_root"),
        ("sensor_root", "sensor_root"),
    ):
        if getattr(args, flag):
            out.append(f"data.navsim.{key}={getattr(args, flag)}")
    return out


DERIVED = "derived-data cache ($DRIFT_DERIVED_CACHE)"  # where the prior goes: drift/data/derived.py


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from drift.data.outdir import OutputLock, check_output, output
    from drift.data.workers import check_workers

    if getattr(args, "workers", None) is not None:
        check_workers(args.workers)
    if args.command == "build":
        from omegaconf import OmegaConf

        from drift.config import load_config
        from drift.data.build import annotation_hook, build_cache
        from drift.errors import DriftError

        overrides = [f"data.source={args.source}", *_navsim_overrides(args), *args.overrides]
        cfg = load_config(args.profile, overrides)
        if args.filter:  # a split's filter may be one the profile does not name yet
            from omegaconf import open_dict

            with open_dict(cfg.data.navsim.filters):
                cfg.data.navsim.filters[args.split] = args.filter
        if args.scenes is None and cfg.data.source != "navsim":
            raise DriftError(f"--scenes is required for source {cfg.data.source}")
        source_config = OmegaConf.to_container(cfg.data[cfg.data.source], resolve=True)
        annotate, annotate_config = annotation_hook(cfg, args.split)
        with output(args.out, "dir", "drift-data build", args.wait):
            manifest = build_cache(
                cfg.data.source, args.split, args.scenes or 0, args.seed, args.out,
                cfg.data.image_width, source_config, args.workers, not args.no_progress,
                annotate, annotate_config,
            )  # fmt: skip
        print(f"{args.out}: {manifest['count']} scenes, content hash {manifest['content_hash']}")
        if manifest.get("problems"):
            kinds = ", ".join(f"{k} ({n})" for k, n in manifest["problems"].items())
            print(f"{args.out}: skipped: {kinds}; details in {args.out}/problems.json")
    elif args.command == "export-navsim":
        from drift.data.navsim.export import export_navsim

        aliases = dict(_pair(a, "--map-alias") for a in args.map_alias)
        with output(args.out, "dir", "drift-data export-navsim", args.wait):
            summary = export_navsim(
                args.scenes, args.out, args.data_split, aliases, progress=not args.no_progress
            )
        print(summary)
    elif args.command == "prepare":
        from drift.config import load_config
        from drift.data.build import data_root, ensure_splits

        cfg = load_config(args.profile, args.overrides)
        root = data_root(args.data_dir, cfg.data.root)
        check_output(root, "dir", "--data-dir")
        for split, path in ensure_splits(cfg, root, args.workers, not args.no_progress).items():
            print(f"{split}: {path}")
    elif args.command == "info":
        from drift.data.info import cache_info

        print(cache_info(args.cache))
    elif args.command == "show":
        from drift.data.show import show_scene

        check_output(args.out, "file")
        print(show_scene(args.cache, args.token, args.out))
    elif args.command == "prior":
        from drift.data.prior import draw_prior, ensure_prior, load_prior, prior_path

        if args.png:
            check_output(args.png, "file", "--png")
        path = prior_path(args.scenes)
        check_output(path, "file", DERIVED)
        with OutputLock(path, "drift-data prior", args.wait, DERIVED):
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
