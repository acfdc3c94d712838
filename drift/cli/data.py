"""drift-data: build, inspect, draw and verify scene caches (its parser, then the commands)."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from drift.cli import (
    add_command,
    add_commands,
    add_data_dir,
    add_executor,
    add_no_progress,
    add_profile,
    add_set,
    add_wait,
    make_parser,
    run,
)

# the smoke profile's splits (drift/experiments/splits.py split_dir): the examples build and read them
# in a minute or two on 2 cores, and drift-ablate / drift-train --profile smoke reuse them
SMOKE_TEST = "data/synth/smoke-test"
SMOKE_TRAIN = "data/synth/smoke-train"
UNCURATED_VAL = "data/synth/smoke-val-uncurated"


def build_parser() -> argparse.ArgumentParser:
    """drift-data and its subcommands (tests/test_cli_help.py walks them)."""
    parser = make_parser(
        "drift-data",
        "Build, inspect, draw and verify scene caches: the folders of scenes (shards, maps, "
        "manifest.json with every file's sha256) that every other command reads.",
        f"drift-data build --profile smoke --split test --scenes 100 --seed 0 --out {SMOKE_TEST}",
    )
    sub = add_commands(parser)

    _add_build(sub)
    _add_export_and_prepare(sub)
    _add_inspection(sub)
    _add_prior_and_stats(sub)
    return parser


def _add_build(sub: Any) -> None:
    """drift-data build."""
    build = add_command(
        sub, "build", "build one split of a source into a scene cache",
        [f"drift-data build --source synth --profile smoke --split test --scenes 100 --seed 0 "
         f"--out {SMOKE_TEST} --workers 2",
         "drift-data build --profile cpu --split train --scenes 20000 --out /shared/synth/train "
         "--executor ray --set executor.ray.address=head:6379"],
        description="Build one split of a source into a scene cache. The synth source runs "
        "SUMO on four real road networks; navsim converts the real NAVSIM logs. An interrupted "
        "build resumes when the same command is rerun, and a rerun repairs any file that fails "
        "verification.",
        note="The first example is the smoke profile's test split: drift-ablate --profile smoke "
        "finds it there and does not build it again. drift-data prepare builds every split of a "
        "profile. The second builds one shard per Ray task on an existing cluster (or the one "
        "RAY_ADDRESS names) into a folder every node sees; --executor slurm makes the shards a "
        "SLURM job array. Either gives the content hash of a local build.",
    )  # fmt: skip
    build.add_argument("--source", default="synth", help="registered source: synth or navsim")
    build.add_argument(
        "--split", required=True,
        help="split name: train, val or test (synth); navtrain, navtest, ... (navsim). The "
        "splits of data.curation.splits (val, test, navtest) get the metric cache (PDM-Closed) "
        "and, for synth, the curation",
    )  # fmt: skip
    build.add_argument(
        "--scenes", type=int, default=None,
        help="number of scenes, required for synth (navsim: the scene filter decides)",
    )  # fmt: skip
    build.add_argument(
        "--seed", type=int, default=0, help="split seed: traffic demand, sampling, tokens"
    )
    build.add_argument("--out", required=True, help="cache directory (resumes if interrupted)")
    build.add_argument(
        "--workers", type=int, default=1,
        help="parallel shard builders, at least 1 (local; on ray / slurm the cluster decides)",
    )  # fmt: skip
    add_profile(build)
    add_set(build, "the profile", "data.synth.shard_size=50")
    add_executor(build)
    add_no_progress(build)
    add_wait(build)
    navsim = build.add_argument_group("navsim source (README: Real NAVSIM data)")
    navsim.add_argument(
        "--openscene-root",
        help="OPENSCENE_DATA_ROOT: holds navsim_logs/ and sensor_blobs/ "
        "(default: $OPENSCENE_DATA_ROOT)",
    )
    navsim.add_argument(
        "--maps-root",
        help="NUPLAN_MAPS_ROOT: nuplan-maps-v1.0.json and the GPKGs (default: $NUPLAN_MAPS_ROOT)",
    )
    navsim.add_argument(
        "--sensor-root", help="camera images (default: OPENSCENE_ROOT/sensor_blobs)"
    )
    navsim.add_argument(
        "--filter",
        help="NAVSIM scene-filter YAML of the split, e.g. navtest.yaml (default: the devkit's, "
        "under $NAVSIM_DEVKIT_ROOT)",
    )


def _add_export_and_prepare(sub: Any) -> None:
    """drift-data export-navsim and prepare."""
    export = add_command(
        sub, "export-navsim",
        "write a scene cache in NAVSIM's formats: log pickles, GPKG maps, JPEGs, filter",
        f"drift-data export-navsim --scenes {SMOKE_TEST} --out data/navsim-export/smoke-test",
        description="Write a scene cache as a folder in NAVSIM's formats (log pickles, nuPlan "
        "GPKG maps, camera JPEGs, a scene filter) that NAVSIM's SceneLoader and nuPlan's map "
        "factory open unmodified (README: Real NAVSIM data).",
    )  # fmt: skip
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
        "nuPlan and NAVSIM open; repeatable (default: DRT=us-nv-las-vegas-strip, "
        "bs3d=us-ma-boston, fkk_in=us-pa-pittsburgh-hazelwood, A10KW=sg-one-north)",
    )
    add_no_progress(export)
    add_wait(export)

    prepare = add_command(
        sub, "prepare", "build every split the profile needs into the data directory",
        ["drift-data prepare --profile smoke --workers 2",
         "drift-data prepare --profile cpu --data-dir /shared/data --executor slurm "
         "--set executor.slurm.partition=cpu"],
        description="Build every split the profile names (data.splits: train, val, test for "
        "synth) that the data directory does not hold yet, at data/<source>/<split> (cpu) or "
        "data/<source>/<profile>-<split>; each build says what it builds and about how long it "
        "takes. drift-train and drift-ablate do the same for the splits they need.",
    )  # fmt: skip
    add_profile(prepare)
    add_set(prepare, "the profile", "data.synth.shard_size=50")
    add_data_dir(prepare)
    prepare.add_argument(
        "--workers", type=int, default=2,
        help="parallel shard builders, at least 1 (local; on ray / slurm the cluster decides)",
    )  # fmt: skip
    add_executor(prepare)
    add_no_progress(prepare)


def _add_inspection(sub: Any) -> None:
    """drift-data info, show and verify."""
    info = add_command(
        sub, "info", "counts, command distribution, speed histogram of a scene cache",
        f"drift-data info {SMOKE_TEST}",
    )  # fmt: skip
    info.add_argument("cache", help="scene cache directory")

    show = add_command(
        sub, "show", "draw one scene: its BEV map beside the 4 camera frames",
        f"drift-data show {SMOKE_TEST} --out scene.jpg",
        description="Draw one scene: the BEV map (roads, agents, route, the human's 4 s) "
        "beside the front camera's last 4 frames. The format follows the extension of --out: .png, .jpg / .jpeg, "
        ".pdf or .svg.",
    )  # fmt: skip
    show.add_argument("cache", help="scene cache directory")
    show.add_argument("--token", default=None, help="scene token (default: the first scene)")
    show.add_argument("--out", required=True, help="figure file: .png, .jpg, .jpeg, .pdf or .svg")
    show.add_argument(
        "--bev", default=None, metavar="FILE",
        help="also draw the bev encoder's input raster (its default 64 × 64 px over 64 m), one "
        "panel per channel, to FILE (.png, .jpg, .jpeg, .pdf or .svg)",
    )  # fmt: skip

    verify = add_command(
        sub, "verify", "check a scene cache: every file's sha256, the manifest, the shard markers",
        f"drift-data verify {SMOKE_TEST}",
        description="Check a scene cache: every file against its sha256 in manifest.json, and "
        "the manifest and shard markers against the shards (counts, tokens unique and "
        "present). Exit 2 with the problems when any fails; rerunning the build repairs them.",
    )  # fmt: skip
    verify.add_argument("cache", help="scene cache directory")


def _add_prior_and_stats(sub: Any) -> None:
    """drift-data prior and curation-stats."""
    prior = add_command(
        sub, "prior",
        "unconditional prior: per scene, 32 diverse experts of other scenes (paper §IV-A)",
        [f"drift-data prior --scenes {SMOKE_TRAIN} --workers 2 --png prior.png",
         f"drift-data prior --scenes {SMOKE_TRAIN} --executor ray "
         "--set executor.ray.address=head:6379"],
        description="Compute the unconditional prior of a scene cache: per scene, 32 diverse "
        "expert trajectories of other scenes that stay inside its drivable area (paper §IV-A). "
        "The scene cache is only read: the prior is stored in the derived-data cache, "
        "$DRIFT_DERIVED_CACHE/<content hash>/prior.npz (else $XDG_CACHE_HOME/drift/derived/ or "
        "~/.cache/drift/derived/; drift/data/derived.py), and recomputed only when the scenes or "
        "parameters change. drift-train computes it on its own when missing.",
    )  # fmt: skip
    prior.add_argument("--scenes", required=True, help="scene cache to compute the prior for")
    prior.add_argument(
        "--pool", default=None,
        help="scene cache of candidate experts (default: --scenes; for val / test, the train "
        "cache)",
    )  # fmt: skip
    prior.add_argument(
        "--workers", type=int, default=1,
        help="processes, at least 1 (scenes grouped by map; local only, on ray / slurm the "
        "cluster decides)",
    )  # fmt: skip
    prior.add_argument("--seed", type=int, default=0, help="candidate subsets and FPS starts")
    prior.add_argument("--png", default=None, help="also draw one scene's set over its BEV map")
    prior.add_argument("--token", default=None, help="scene of --png (default: the first)")
    add_executor(prior, with_set=True)
    add_no_progress(prior)
    add_wait(prior)

    stats = add_command(
        sub, "curation-stats",
        "human failures and CV PDMS of an uncurated cache (choose thresholds on val)",
        [
            f"drift-data build --profile smoke --split val --scenes 50 --out {UNCURATED_VAL} "
            "--set data.curation.enabled=false",
            f"drift-data curation-stats {UNCURATED_VAL}",
        ],
        description="Print the human's failures and the constant-velocity agent's PDMS on an "
        "uncurated cache, and what each data.curation.cv_max_pdms threshold would keep: the "
        "table the curation thresholds are chosen from (on val, never on test). Build the cache "
        "uncurated first, as the first example does.",
    )  # fmt: skip
    stats.add_argument(
        "cache", help="uncurated scene cache with the metric cache (built with "
        "--set data.curation.enabled=false)",
    )  # fmt: skip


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
    args = build_parser().parse_args(argv)
    from drift.cli import executor_from_args
    from drift.data.outdir import OutputLock, check_output, output
    from drift.data.workers import check_workers
    from drift.executors.parallel import using

    if getattr(args, "workers", None) is not None:
        check_workers(args.workers)
    # where the shards and chunks run: build and prepare take executor.* from their profile and
    # --set; prior has no profile (cpu's) and a --set of executor.* keys only
    executor = (
        executor_from_args(args, only=args.command == "prior")
        if hasattr(args, "executor")
        else None
    )
    if args.command == "build":
        from omegaconf import OmegaConf

        from drift.config import load_config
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
        from drift.data.build import build_cache  # the builder and the scorer (the metric
        from drift.experiments.splits import annotation_hook  # cache) after the checks above

        annotate, annotate_config = annotation_hook(cfg, args.split)
        with output(args.out, "dir", "drift-data build", args.wait), using(executor):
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
        from drift.experiments.splits import data_root, ensure_splits

        cfg = load_config(args.profile, args.overrides)
        root = data_root(args.data_dir, cfg.data.root)
        check_output(root, "dir", "--data-dir")
        with using(executor):
            paths = ensure_splits(cfg, root, args.workers, not args.no_progress)
        for split, path in paths.items():
            print(f"{split}: {path}")
    elif args.command == "info":
        from drift.data.info import cache_info

        print(cache_info(args.cache))
    elif args.command == "show":
        from drift.data.show import show_scene

        check_output(args.out, "file")
        if args.bev is not None:
            check_output(args.bev, "file")
        print(show_scene(args.cache, args.token, args.out))
        if args.bev is not None:
            from drift.data.show import show_bev_raster

            print(show_bev_raster(args.cache, args.token, args.bev))
    elif args.command == "prior":
        from drift.data.prior.build import ensure_prior
        from drift.data.prior.file import draw_prior, load_prior, prior_path

        if args.png:
            check_output(args.png, "file", "--png")
        path = prior_path(args.scenes)
        check_output(path, "file", DERIVED)
        with OutputLock(path, "drift-data prior", args.wait, DERIVED), using(executor):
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
