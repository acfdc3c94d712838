"""drift-bench: latency and throughput benchmarks.

``drift-bench latency [--profile P] [--device cpu|cuda] [--k 1,8,16,48,96] [--run DIR]
[--threads 1] [--out FILE.json] [--quick]`` times the planner at batch 1 under protocol
drift-latency-v2 (drift/experiments/bench/latency.py): the proposal module and the full model,
generators drift, diffusion and none, eager and torch.compile, fp32 and bf16, a K sweep; JSON for
drift-report --bench. ``--flops`` also counts the FLOPs of one module and one full forward.

``drift-bench train-throughput [--profile P] [--device cpu|cuda] [--steps 30] [--flops]`` times
optimizer steps of training stage 2 (or ``--stage 1``) on synthetic batches at the profile's batch
size; ``--flops`` also counts the FLOPs of one step (torch's FlopCounterMode).

``drift-bench scorer --scenes DIR [--limit N] [--agent NAME]`` scores an agent's trajectories on
the scenes of a scene cache with the reference PDM scorer and with the fast one (v1 + v2), and
prints scenes per second of each (1 and ``--workers`` processes) and their ratio, with the
machine. ``--golden FILE [FILE]`` takes the cases of golden files instead (their own
trajectories; a v1 and a v2 file are paired case by case).

``drift-bench metric-cache --scenes DIR [--limit N] [--versions v1,v2]`` computes PDM-Closed
and the metric cache of the scenes with our fast path and the reference one in one run and prints
ms per scene, scenes per second, their ratio, NAVSIM's figure and the machine.

``drift-bench build --scenes N --split train|test [--workers W] [--source synth]`` builds a
scene cache into a temporary directory and prints wall time, scenes/s, peak RSS and each build
stage's share (simulate, select, cut, curate, render, write), with the machine.

``drift-bench startup [--repeats 5]`` starts every console script in fresh processes with
--help and with a first cheap call and prints the median seconds of each, with the machine.

``drift-bench closed-loop --scenes DIR [--planner P] [--episodes 4] [--workers W]`` runs
closed-loop episodes in SUMO (drift-sim) and prints episodes per minute, with the machine.

``drift-bench scaling --sizes 100,300,1000 --out reports/scaling.md`` measures build, prior,
training and scoring cost at each size in fresh processes, fits and extrapolates them to navtest
and navtrain sizes (drift/experiments/bench/scaling.py).

Why over 400 lines: one argument parser and one short dispatch per benchmark subcommand; each
benchmark's library lives elsewhere (drift/scoring/bench*.py, drift/experiments/bench/).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from drift.cli import add_command, add_commands, add_profile, add_set, make_parser, run
from drift.data.outdir import check_output
from drift.data.workers import check_workers
from drift.errors import DriftError

if TYPE_CHECKING:
    import numpy as np

    from drift.experiments.bench.spec import LatencySpec


GOLDEN = "tests/data/golden/golden_v1.json tests/data/golden/golden_v2.json"


def build_parser() -> argparse.ArgumentParser:
    """drift-bench and its subcommands."""
    parser = make_parser(
        "drift-bench",
        __doc__,
        "drift-bench latency --profile smoke --quick --out runs/bench/latency-smoke.json",
    )
    sub = add_commands(parser)
    scorer = add_command(
        sub, "scorer", "reference vs fast PDM scorer: scenes per second and agreement",
        [
            f"drift-bench scorer --golden {GOLDEN}",
            "drift-bench scorer --scenes data/synth/smoke-test --limit 50 --workers 2",
        ],
        description="Score an agent's trajectories on a scene cache (or the cases of golden "
        "files) with the reference PDM scorer and the fast one (v1 and v2); print scenes per "
        "second of each at 1 and --workers processes, their ratio and the machine. Exit 1 when "
        "the two disagree.",
    )  # fmt: skip
    source = scorer.add_mutually_exclusive_group(required=True)
    source.add_argument("--scenes", help="scene cache directory (scenes need PDM-Closed fields)")
    source.add_argument(
        "--golden", nargs="+", metavar="FILE", help="golden file(s): v1 and / or v2, paired by case"
    )
    scorer.add_argument("--limit", type=int, default=None, help="at most this many scenes")
    scorer.add_argument(
        "--agent", default="constant_velocity", help="registered agent (with --scenes)"
    )
    scorer.add_argument("--versions", default="v1,v2", help="v1, v2 or v1,v2")
    scorer.add_argument("--workers", type=int, default=2, help="processes for the fast path")
    scorer.add_argument("--repeats", type=int, default=3, help="fast timings: best of this many")
    scorer.add_argument(
        "--reference-limit",
        type=int,
        default=50,
        help="time (and check) the slow reference path on this many scenes",
    )
    scorer.add_argument("--chunk", type=int, default=64, help="scenes per fast-path call")
    scorer.add_argument("--repeat-to", type=int, default=None, metavar="N", help="time N scenes: "
                        "the scenes repeated in order (12146: navtest's size)")  # fmt: skip
    scorer.add_argument(
        "--solver",
        choices=("pinv", "solve"),
        default="pinv",
        help="simulator least squares: pinv (bit-identical to the reference) or solve",
    )
    scorer.add_argument(
        "--add-pdm-closed",
        action="store_true",
        help="run PDM-Closed for scenes cached without it (slow; not timed)",
    )
    scorer.add_argument("--json", dest="json_out", default=None, help="also write the report here")

    _add_metric_cache(sub)
    _add_scaling(sub)

    # no `choices=`: a bad value is a one-line DriftError (exit 2), checked by the library
    latency = add_command(
        sub, "latency", "planner latency at batch 1 (protocol drift-latency-v2)",
        [
            "drift-bench latency --profile smoke --quick --out runs/bench/latency-smoke.json",
            "drift-bench latency --profile cpu --out runs/bench/latency-cpu.json",
        ],
        description="Time the planner at batch 1 under protocol drift-latency-v2 "
        "(drift/experiments/bench/latency.py): the proposal module and the full model, "
        "generators drift, diffusion and none, eager and torch.compile, fp32 and bf16, a K "
        "sweep. The JSON is for drift-report --bench.",
        note="--quick makes few calls (tests, CI): the JSON says so, and they are not protocol "
        "numbers.",
    )  # fmt: skip
    add_profile(latency)
    latency.add_argument("--device", default="cpu", help="cpu or cuda")
    latency.add_argument("--k", default="1,8,16,48,96", help="K sweep: proposal counts")
    latency.add_argument("--run", action="append", default=[], metavar="RUN_DIR",
                         help="time trained runs (repeatable) instead of random-init models")  # fmt: skip
    latency.add_argument("--threads", type=int, default=1, help="intra-op threads")
    latency.add_argument("--out", default=None, help="write the JSON report here (atomically)")
    latency.add_argument("--quick", action="store_true",
                         help="few calls (tests, CI); the JSON says so; not protocol numbers")  # fmt: skip
    latency.add_argument("--compile", dest="compile_modes", default=None,
                         help="eager,default[,reduce-overhead] (default: eager,default and on "
                         "CUDA also reduce-overhead)")  # fmt: skip
    latency.add_argument("--precision", default="fp32,bf16", help="fp32,bf16[,fp16]")
    latency.add_argument("--generators", default="drift,diffusion,none",
                         help="random-init generators to time")  # fmt: skip
    latency.add_argument("--seed", type=int, default=0, help="model init and input seed")
    add_set(latency, "the profile (the timed model)", "model.dim=256")
    latency.add_argument("--budget-s", type=float, default=None,
                         help="start no new measurement after this many seconds (skipped rows "
                         "are marked)")  # fmt: skip
    latency.add_argument("--flops", action="store_true",
                         help="also count the FLOPs of one module and one full forward per "
                         "generator (batch 1, torch's FlopCounterMode; untimed, before the rows)")  # fmt: skip

    throughput = add_command(
        sub, "train-throughput", "training steps per second (stage 2, synthetic batches)",
        "drift-bench train-throughput --profile smoke --quick",
        description="Time optimizer steps of training stage 2 (or 1) on synthetic batches at "
        "the profile's batch size: steps and scenes per second.",
    )  # fmt: skip
    add_profile(throughput)
    throughput.add_argument("--device", default="cpu", help="cpu or cuda")
    throughput.add_argument("--steps", type=int, default=30, help="timed steps")
    throughput.add_argument("--warmup", type=int, default=5, help="untimed steps first")
    throughput.add_argument("--batch-size", type=int, default=None,
                            help="batch size (default: the profile's train.batch_size)")  # fmt: skip
    throughput.add_argument("--stage", type=int, default=2, help="training stage: 1 or 2")
    throughput.add_argument("--precision", default="fp32", help="fp32 or bf16 autocast")
    throughput.add_argument("--threads", type=int, default=1, help="intra-op threads")
    throughput.add_argument("--seed", type=int, default=0, help="model init and batch seed")
    add_set(throughput, "the profile (the timed model)", "train.batch_size=32")
    throughput.add_argument("--quick", action="store_true", help="2 steps after 1 warm-up (tests)")
    throughput.add_argument("--out", default=None, help="write the JSON report here")
    throughput.add_argument("--flops", action="store_true",
                            help="also count the FLOPs of one more (untimed) step of the stage "
                            "with torch's FlopCounterMode: flops_per_step, flops_per_scene")  # fmt: skip

    for add in (_add_startup, _add_build, _add_closed_loop):
        add(sub)
    return parser


def _add_closed_loop(sub: argparse._SubParsersAction) -> None:
    """drift-bench closed-loop (drift/closed_loop/bench.py)."""
    closed = add_command(
        sub, "closed-loop", "closed-loop episodes per minute (drift-sim)",
        "drift-bench closed-loop --scenes data/synth/smoke-test --episodes 4",
        description="Run closed-loop episodes of a planner on scenes of an embedded cache "
        "(the first, or spread as the closed_loop grid takes them) into a temporary folder "
        "(drift/closed_loop/bench.py) and print episodes per minute and the median episode "
        "time, with the machine.",
    )  # fmt: skip
    closed.add_argument("--scenes", required=True, help="embedded (synth) scene cache")
    closed.add_argument("--planner", default="constant_velocity", help="as drift-sim --planner")
    closed.add_argument("--episodes", type=int, default=4, help="scenes to drive")
    closed.add_argument("--seconds", type=float, default=15.0, help="episode length")
    closed.add_argument("--mode", default="reactive", choices=("reactive", "log-replay"),
                        help="as drift-sim --mode")  # fmt: skip
    closed.add_argument("--workers", type=int, default=1, help="episode processes")
    closed.add_argument("--select", default="first", choices=("first", "spread"),
                        help="as drift-sim --select: first scenes share their logs' "
                        "re-simulation, spread ones (the grid's) mostly do not")  # fmt: skip
    closed.add_argument("--json", dest="json_out", default=None, help="also write the report here")


def _add_build(sub: argparse._SubParsersAction) -> None:
    """drift-bench build (drift/experiments/bench/build.py)."""
    build = add_command(
        sub, "build", "a scene-cache build: wall time, scenes/s, peak RSS, each stage's share",
        "drift-bench build --scenes 100 --split train --workers 1",
        description="Build a scene cache into a temporary directory as drift-data build does "
        "(the profile's source config; the scorer's curation on the splits that get it) and "
        "print wall time, scenes per second, peak RSS, SUMO simulations and each stage's share "
        "(drift/experiments/bench/build.py), with the machine.",
    )  # fmt: skip
    build.add_argument("--scenes", type=int, required=True, help="scenes to build")
    build.add_argument("--split", default="train", help="split: train, val or test")
    build.add_argument("--workers", type=int, default=1, help="build processes")
    build.add_argument("--source", default="synth", help="registered scene source")
    build.add_argument("--seed", type=int, default=0, help="build seed")
    add_profile(build)
    add_set(build, "the profile (the build's data config)", "data.synth.shard_size=50")
    build.add_argument("--json", dest="json_out", default=None, help="also write the report here")


def _add_startup(sub: argparse._SubParsersAction) -> None:
    """drift-bench startup."""
    startup = add_command(
        sub, "startup", "how soon each command answers: --help and a first call, fresh processes",
        [
            "drift-bench startup",
            "drift-bench startup --repeats 3 --commands drift-predict,drift-eval",
        ],
        description="Start every console script in fresh subprocesses, as a user does: once "
        "with --help (target 1 s) and once with a first cheap call, a mistake it must refuse "
        "in one line before any work (target 2 s); print the median seconds of each, the "
        "targets and the machine (drift/experiments/bench/startup.py). Exit 1 when a call "
        "exits otherwise than expected.",
    )  # fmt: skip
    startup.add_argument("--repeats", type=int, default=5, help="timed starts of each call")
    startup.add_argument("--commands", default=None,
                         help="comma list of console scripts (default: all of them)")  # fmt: skip
    startup.add_argument("--scenes", default=None,
                         help="a scene cache: drift-data's first call is a real drift-data info")  # fmt: skip
    startup.add_argument("--json", dest="json_out", default=None, help="also write the report here")


def _add_metric_cache(sub: argparse._SubParsersAction) -> None:
    """drift-bench metric-cache (drift/scoring/bench_metric_cache.py)."""
    metric_cache = add_command(
        sub, "metric-cache", "PDM-Closed and the metric cache: ours vs the reference, ms/scene",
        "drift-bench metric-cache --scenes data/synth/smoke-test --limit 30",
        description="Compute the build-time metric cache (PDM-Closed with both references, the "
        "v1 / v2 scorer's metric cache) of a scene cache's scenes with our fast PDM-Closed and "
        "with the reference one, in one run on the same scenes; print ms per scene, scenes per "
        "second, the ratios to the reference and to NAVSIM's figure, and the machine "
        "(drift/scoring/bench_metric_cache.py). Exit 1 when the two disagree.",
    )  # fmt: skip
    metric_cache.add_argument("--scenes", required=True, help="scene cache directory")
    metric_cache.add_argument("--limit", type=int, default=None, help="at most this many scenes")
    metric_cache.add_argument("--versions", default="v1,v2", help="v1, v2 or v1,v2")
    metric_cache.add_argument(
        "--curation",
        action="store_true",
        help="also time the build's curation hook on the scenes as candidates (use an uncurated "
        "cache): the profile's data.curation with pdm_closed fast and reference",
    )
    metric_cache.add_argument("--json", dest="json_out", default=None,
                              help="also write the report here")  # fmt: skip


def _add_scaling(sub: argparse._SubParsersAction) -> None:
    """drift-bench scaling (drift/experiments/bench/scaling.py)."""
    scaling = add_command(
        sub, "scaling", "how build, prior, training and scoring cost grow with the scene count",
        [
            "drift-bench scaling --sizes 100,300,1000 --out reports/scaling.md",
            "drift-bench scaling --sizes 10,20,100 --profile smoke --set train.batch_size=4 "
            "--out /tmp/scaling.md",
        ],
        description="At each size build a train split, its prior sets, one training epoch of "
        "each stage, a curated test split and the fast scorer on it, each in a fresh process "
        "(its own peak RSS); fit linear and power laws, extrapolate to navtest (12,146) and "
        "navtrain (103,288) and say where the curve is not linear. Writes OUT (.md), its .json, "
        ".csv, .tex and figures/<name>.png beside it (drift/experiments/bench/scaling.py).",
        note="the default sizes take about 30 minutes on 2 cores (most of it the two builds).",
    )  # fmt: skip
    scaling.add_argument("--sizes", default="100,300,1000",
                         help="scene counts, at least 3 spanning 10x")  # fmt: skip
    scaling.add_argument("--steps", default="build_train,prior,train,build_test,score",
                         help="which measurements (comma list)")  # fmt: skip
    scaling.add_argument("--workers", type=int, default=2, help="build and scoring processes")
    scaling.add_argument("--threads", type=int, default=1, help="torch threads of the training")
    scaling.add_argument("--seed", type=int, default=0, help="build seed")
    scaling.add_argument("--keep", default=None, metavar="DIR",
                         help="build into DIR and keep it (default: a temporary directory)")  # fmt: skip
    add_profile(scaling)
    add_set(scaling, "the profile (every step)", "data.synth.shard_size=50")
    scaling.add_argument("--out", required=True, help="the report (.md); its .json beside it")


_parser = build_parser  # tests/test_bench_latency.py


def latency_spec(args: argparse.Namespace) -> LatencySpec:
    """The checked LatencySpec of parsed ``drift-bench latency`` arguments (DriftError if bad)."""
    from drift.config import PROFILES

    if args.profile not in PROFILES:  # before torch is imported (below): one line at once
        raise DriftError(f"--profile {args.profile!r}: valid are {', '.join(sorted(PROFILES))}")
    from drift.experiments.bench.protocol import COMPILE_MODES, PRECISIONS
    from drift.experiments.bench.spec import LatencySpec, parse_k, parse_list
    from drift.experiments.bench.subjects import GENERATORS

    compile_modes = (
        None if args.compile_modes is None
        else parse_list(args.compile_modes, COMPILE_MODES, "--compile")
    )  # fmt: skip
    spec = LatencySpec(
        profile=args.profile,
        device=args.device,
        ks=parse_k(args.k),
        runs=list(args.run),
        threads=args.threads,
        quick=args.quick,
        compile_modes=compile_modes,
        precisions=parse_list(args.precision, tuple(PRECISIONS), "--precision"),
        generators=parse_list(args.generators, GENERATORS, "--generators"),
        seed=args.seed,
        overrides=list(args.overrides),
        budget_s=args.budget_s,
        flops=args.flops,
    )
    spec.check()
    return spec


def _versions(text: str) -> tuple[str, ...]:
    versions = tuple(v.strip() for v in text.split(",") if v.strip())
    if not versions or any(v not in ("v1", "v2") for v in versions):
        raise DriftError(f"--versions {text!r}: expected v1, v2 or v1,v2")
    return versions


def _from_golden(
    paths: list[str], limit: int | None, versions: tuple[str, ...]
) -> tuple[dict, np.ndarray]:
    import numpy as np

    from drift.scoring.golden import load_golden
    from drift.scoring.metric_cache import from_golden

    files = {}
    for path in paths:
        data = load_golden(path)
        version = "v2" if str(data["format"]).startswith("navsim-epdms") else "v1"
        if version in files:
            raise DriftError(f"{path}: a second {version} golden file; give one per version")
        files[version] = data
    versions = tuple(v for v in versions if v in files)
    if not versions:
        raise DriftError("the golden files hold none of the requested --versions")
    keyed = {
        v: {(s["name"], c["name"]): (s, c) for s in files[v]["scenes"] for c in s["cases"]}
        for v in versions
    }
    order = [k for k in keyed[versions[0]] if all(k in keyed[v] for v in versions)]
    order = order[:limit] if limit is not None else order
    if not order:
        raise DriftError("the golden files have no case in common")
    caches: dict[str, list] = {v: [] for v in versions}
    poses = []
    for key in order:
        for v in versions:
            scene, _ = keyed[v][key]
            caches[v].append(from_golden(scene, v))  # a fresh cache per case: nothing shared
        poses.append(np.asarray(keyed[versions[0]][key][1]["trajectory_local"], dtype=np.float64))
    return caches, np.stack(poses)


def _from_scenes(
    path: str, limit: int | None, agent_name: str, versions: tuple[str, ...], add_pdm: bool
) -> tuple[dict, np.ndarray]:
    if not Path(path).exists():  # before the scorer's imports (scipy: seconds on 2 cores)
        raise DriftError(f"{path}: no such scene cache")
    import numpy as np

    from drift.data.cache import SceneCache
    from drift.registry import AGENTS
    from drift.scoring.metric_cache import from_scene

    cache = SceneCache(path)
    agent = AGENTS.create(agent_name)
    tokens = cache.tokens[:limit] if limit is not None else cache.tokens
    if not tokens:
        raise DriftError(f"{path}: no scenes")
    caches: dict[str, list] = {v: [] for v in versions}
    poses = []
    for token in tokens:
        scene = cache.scene(token)
        layers = cache.map(scene.map_name)
        # both references: v1-ranked for PDMS, v2-ranked for EPDMS (a cache from before the
        # v2 reference has only the first)
        if "pdm_states" not in scene.extras or "pdm_states_v2" not in scene.extras:
            if not add_pdm:
                raise DriftError(
                    f"{path}: scene {token} has no (or no v2-ranked) PDM-Closed fields; rebuild "
                    "the cache with this version or pass --add-pdm-closed"
                )
            from drift.scoring.curation import add_pdm_closed

            add_pdm_closed(scene, layers)
        for v in versions:
            caches[v].append(from_scene(scene, layers, v))
        poses.append(np.asarray(agent.plan(scene), dtype=np.float64))
    return caches, np.stack(poses)


def _run_build(args: argparse.Namespace) -> int:
    """drift-bench build: the report, printed (and written with --json)."""
    from drift.experiments.bench.build import bench_build, format_build

    check_workers(args.workers)
    if args.json_out:
        check_output(args.json_out, "file", "--json")
    report = bench_build(
        args.scenes, args.split, args.workers, args.source, args.profile, args.seed,
        list(args.overrides),
    )  # fmt: skip
    print(format_build(report))
    if args.json_out:
        from drift.data.atomic import atomic_write_json

        atomic_write_json(args.json_out, report)
        print(f"wrote {args.json_out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "latency":
        spec = latency_spec(args)  # a bad --profile is one line before torch is imported
        if args.out:
            check_output(args.out, "file")
            Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        from drift.experiments.bench.latency import run_latency
        from drift.experiments.bench.summary import format_latency

        report = run_latency(spec, args.out)
        print(format_latency(report))
        if args.out:
            print(f"wrote {args.out}")
        return 0
    if args.command == "train-throughput":
        from drift.config import PROFILES
        from drift.data.atomic import atomic_write_json

        if args.profile not in PROFILES:
            raise DriftError(f"--profile {args.profile!r}: valid are {', '.join(sorted(PROFILES))}")
        if args.out:
            check_output(args.out, "file")
        from drift.experiments.bench.throughput import format_throughput, train_throughput

        steps, warmup = (2, 1) if args.quick else (args.steps, args.warmup)
        report = train_throughput(
            profile=args.profile, device=args.device, steps=steps, warmup=warmup,
            batch_size=args.batch_size, stage=args.stage, precision=args.precision,
            threads=args.threads, seed=args.seed, overrides=list(args.overrides),
            out=args.out, flops=args.flops,
        )  # fmt: skip
        report["quick"] = bool(args.quick)
        print(format_throughput(report))
        if args.out:
            atomic_write_json(args.out, report)
            print(f"wrote {args.out}")
        return 0
    if args.command == "scaling":
        from drift.experiments.bench.scaling import run_scaling
        from drift.experiments.bench.scaling_report import format_scaling, write_scaling_report

        check_workers(args.workers)
        check_output(args.out, "file")
        try:
            sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
        except ValueError:
            raise DriftError(f"--sizes {args.sizes!r}: comma-separated scene counts") from None
        steps = tuple(s.strip() for s in args.steps.split(",") if s.strip())
        report = run_scaling(
            sizes, args.profile, list(args.overrides), steps, args.workers, args.threads,
            args.seed, args.keep,
        )  # fmt: skip
        print(format_scaling(report))
        for path in write_scaling_report(report, args.out):
            print(f"wrote {path}")
        return 0
    if args.command == "build":
        return _run_build(args)
    if args.command == "closed-loop":
        from drift.closed_loop.bench import bench_closed_loop, format_closed_loop

        check_workers(args.workers)
        if args.episodes < 1:
            raise DriftError(f"--episodes {args.episodes}: at least 1")
        report = bench_closed_loop(args.scenes, args.planner, args.episodes, args.seconds,
                                   args.mode, args.workers, args.select)  # fmt: skip
        print(format_closed_loop(report))
        if args.json_out:
            from drift.data.atomic import atomic_write_json

            atomic_write_json(args.json_out, report)
        return 0
    if args.command == "startup":
        from drift.experiments.bench.startup import startup_command

        return startup_command(args.repeats, args.scenes, args.commands, args.json_out)
    if args.command == "metric-cache":
        from drift.scoring.bench_metric_cache import metric_cache_command

        return metric_cache_command(
            args.scenes, args.limit, _versions(args.versions), args.curation, args.json_out
        )
    if args.command == "scorer":
        versions = _versions(args.versions)
        if args.limit is not None and args.limit < 1:
            raise DriftError("--limit must be at least 1")
        check_workers(args.workers)
        if args.json_out:
            check_output(args.json_out, "file", "--json")
        if args.golden:
            caches, poses = _from_golden(args.golden, args.limit, versions)
        else:
            caches, poses = _from_scenes(
                args.scenes, args.limit, args.agent, versions, args.add_pdm_closed
            )
        from drift.scoring.bench import bench_scorer, format_report

        workers = sorted({1, args.workers})
        report = bench_scorer(
            caches,
            poses,
            repeats=args.repeats,
            workers=workers,
            reference_limit=args.reference_limit,
            chunk=args.chunk,
            solver=args.solver,
            repeat_to=args.repeat_to,
        )
        print(format_report(report))
        if args.json_out:
            from drift.data.atomic import atomic_write_bytes

            atomic_write_bytes(args.json_out, json.dumps(report, indent=2, default=float).encode())
        return 1 if report["agreement"]["mismatches"] else 0
    return 0


def entry() -> None:
    sys.exit(run(main))


if __name__ == "__main__":
    entry()
