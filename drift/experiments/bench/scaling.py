"""``drift-bench scaling``: how the cost of the pipeline grows with the number of scenes.

Protocol ``drift-scaling-v1``. For each size n (at least 3, spanning 10×), in this order:

  build_train  ``build_cache`` of a train split of n scenes (no metric cache, as drift-data build)
  prior        ``ensure_prior`` of it (the drift loss's unconditional sets; one process, as the
               trainer calls it), into a derived-data cache of the run
  train        ``drift.train.run.train`` for one epoch of each stage (prior already made),
               ``train.num_workers`` and the profile's batch, ``--threads`` torch threads
  build_test   ``build_cache`` of a curated test split of n kept scenes (PDM-Closed, curation)
  score        the fast scorer (``evaluate(path="fast")``, v1 + v2) of the constant-velocity agent
               on those test scenes, ``--workers`` processes

Each measurement is a fresh ``python -m drift.experiments.bench.scaling`` process: its peak RSS
(``os.wait4``: the largest of the process and the workers or SUMO it waited for) and CPU seconds
are of that step alone, and an import or a cache of one step never helps the next. The child
times its own work (``work_s``, imports excluded); the parent adds the process's wall and CPU
(imports included). The fits, the extrapolation and the report are drift/experiments/bench/
scaling_fit.py.
"""

from __future__ import annotations

import datetime
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from drift.errors import DriftError

PROTOCOL = "drift-scaling-v1"
MODULE = "drift.experiments.bench.scaling"
STEPS = ("build_train", "prior", "train", "build_test", "score")
AGENT = "constant_velocity"  # the scored agent: cheap to predict, every scene scored in full


# ---- the child: one measurement ---------------------------------------------------------------
def _disk_mb(path: Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 2**20


def _build(spec: dict) -> dict:
    from omegaconf import OmegaConf

    from drift.config import load_config
    from drift.data.build import build_cache
    from drift.experiments.splits import annotation_hook

    cfg = load_config(spec["profile"], spec["overrides"])
    source_config = OmegaConf.to_container(cfg.data[cfg.data.source], resolve=True)
    annotate, annotate_config = annotation_hook(cfg, spec["split"])
    start = time.perf_counter()
    manifest = build_cache(
        cfg.data.source, spec["split"], spec["scenes"], spec["seed"], spec["out"],
        cfg.data.image_width, source_config, spec["workers"], False, annotate, annotate_config,
    )  # fmt: skip
    return {
        "work_s": time.perf_counter() - start,
        "scenes": manifest["count"],
        "candidates": manifest["selection"]["candidates"],
        "curated": annotate is not None,
        "disk_mb": _disk_mb(Path(spec["out"])),
    }


def _prior(spec: dict) -> dict:
    from drift.data.prior.build import ensure_prior

    start = time.perf_counter()
    ensure_prior(spec["scenes_dir"], progress=False)
    return {"work_s": time.perf_counter() - start}


def _train(spec: dict) -> dict:
    import torch

    from drift.config import load_config
    from drift.train.run import steps_per_epoch, train

    torch.set_num_threads(spec["threads"])
    cfg = load_config(spec["profile"], spec["overrides"])
    start = time.perf_counter()
    train(cfg, spec["out"], spec["scenes_dir"], progress=False)
    work = time.perf_counter() - start
    stage_s = json.loads((Path(spec["out"]) / "train_time.json").read_text())
    from drift.data.cache import SceneCache

    return {
        "work_s": work,
        "epoch_s": sum(stage_s.values()),  # one epoch of each stage
        "stage_s": stage_s,
        "steps_per_epoch": steps_per_epoch(len(SceneCache(spec["scenes_dir"])), cfg),
        "batch_size": int(cfg.train.batch_size),
        "threads": spec["threads"],
    }


def _score(spec: dict) -> dict:
    from drift.data.predictions import load_predictions
    from drift.experiments.predict import predict_agent
    from drift.scoring.evaluate import evaluate

    predictions = Path(spec["out"])
    start = time.perf_counter()
    predict_agent(AGENT, spec["scenes_dir"], predictions, progress=False)
    predicted = time.perf_counter()
    rows = evaluate(spec["scenes_dir"], load_predictions(predictions), ("pdms", "epdms"),
                    workers=spec["workers"], progress=False, path="fast")  # fmt: skip
    return {
        "work_s": time.perf_counter() - predicted,
        "predict_s": predicted - start,
        "scenes": len(rows["pdms"]),
        "workers": spec["workers"],
        "agent": AGENT,
    }


CHILDREN = {"build_train": _build, "build_test": _build, "prior": _prior, "train": _train,
            "score": _score}  # fmt: skip


def child_main(argv: list[str]) -> int:
    """``python -m drift.experiments.bench.scaling STEP SPEC_JSON OUT_JSON``."""
    step, spec, out = argv
    result = CHILDREN[step](json.loads(spec))
    Path(out).write_text(json.dumps(result))
    return 0


# ---- the parent: one fresh process per measurement --------------------------------------------
def measure(step: str, spec: dict, log: Path, env: dict[str, str]) -> dict:
    """Run one step in a fresh process; its result with the process's wall, CPU and peak RSS."""
    result_path = log.with_suffix(".json")
    start = time.perf_counter()
    load_before = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    with open(log, "w") as handle:
        proc = subprocess.Popen(
            [sys.executable, "-m", MODULE, step, json.dumps(spec), str(result_path)],
            stdout=handle, stderr=subprocess.STDOUT, env=env,
        )  # fmt: skip
        _, status, usage = os.wait4(proc.pid, 0)  # the rusage of this child and what it reaped
        proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        tail = log.read_text().strip().splitlines()[-1:] or ["(no output)"]
        raise DriftError(f"scaling step {step} at {spec.get('scenes', '?')} scenes failed "
                         f"(exit {proc.returncode}): {tail[0][:200]}; log {log}")  # fmt: skip
    result = json.loads(result_path.read_text())
    peak_kib = usage.ru_maxrss if sys.platform != "darwin" else usage.ru_maxrss / 1024
    return result | {
        "process_wall_s": time.perf_counter() - start,
        "process_cpu_s": usage.ru_utime + usage.ru_stime,
        "peak_rss_mb": peak_kib / 1024,
        "load_average_before": load_before,
    }


def check_sizes(sizes: list[int], steps: tuple[str, ...]) -> list[int]:
    """Sorted distinct sizes: at least 3, the largest ≥ 10× the smallest (one line if not)."""
    sizes = sorted(set(sizes))
    if len(sizes) < 3 or min(sizes) < 1 or max(sizes) < 10 * min(sizes):
        raise DriftError(
            f"--sizes {','.join(map(str, sizes))}: need at least 3 positive sizes, the largest "
            "at least 10× the smallest (a curve, not a point)"
        )
    unknown = sorted(set(steps) - set(STEPS))
    if unknown or not steps:
        raise DriftError(f"--steps {','.join(steps)}: choose from {','.join(STEPS)}")
    if "score" in steps and "build_test" not in steps:
        raise DriftError("--steps: score needs build_test (it scores the built test scenes)")
    if {"prior", "train"} & set(steps) and "build_train" not in steps:
        raise DriftError("--steps: prior and train need build_train (they read its scenes)")
    return sizes


def _spec(step: str, n: int, work: Path, args: dict) -> dict:
    base = {"profile": args["profile"], "overrides": list(args["overrides"]), "scenes": n}
    train_dir, test_dir = work / f"train-{n}", work / f"test-{n}"
    if step in ("build_train", "build_test"):
        split = "train" if step == "build_train" else "test"
        return base | {"split": split, "seed": args["seed"], "workers": args["workers"],
                       "out": str(train_dir if split == "train" else test_dir)}  # fmt: skip
    if step == "prior":
        return base | {"scenes_dir": str(train_dir)}
    if step == "train":
        epochs = ["train.stage1_epochs=1", "train.stage2_epochs=1"]
        return base | {"overrides": base["overrides"] + epochs, "threads": args["threads"],
                       "scenes_dir": str(train_dir), "out": str(work / f"run-{n}")}  # fmt: skip
    return base | {"scenes_dir": str(test_dir), "workers": args["workers"],
                   "out": str(work / f"predictions-{n}.npz")}  # fmt: skip


def run_scaling(
    sizes: list[int],
    profile: str = "cpu",
    overrides: list[str] | None = None,
    steps: tuple[str, ...] = STEPS,
    workers: int = 2,
    threads: int = 1,
    seed: int = 0,
    keep: str | Path | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Every step at every size, each in its own process; the report (a dict, JSON-ready)."""
    from drift.config import load_config
    from drift.experiments.bench.scaling_fit import fit_all
    from drift.scoring.bench import machine

    sizes = check_sizes(sizes, steps)
    load_config(profile, list(overrides or []))  # a bad profile or override: one line, now
    args = {"profile": profile, "overrides": list(overrides or []), "workers": workers,
            "threads": threads, "seed": seed}  # fmt: skip
    report: dict[str, Any] = {
        "protocol": PROTOCOL,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": machine(),
        "command_args": args | {"sizes": sizes, "steps": list(steps)},
        "measurements": {step: [] for step in steps},
    }
    with tempfile.TemporaryDirectory(prefix="drift-scaling-") as tmp:
        work = Path(keep) if keep is not None else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        env = os.environ | {"DRIFT_DERIVED_CACHE": str(work / "derived"),
                            "OMP_NUM_THREADS": str(threads)}  # fmt: skip
        start = time.perf_counter()
        for n in sizes:
            for step in steps:
                if progress:
                    print(f"scaling: {step} at {n} scenes ...", file=sys.stderr, flush=True)
                result = measure(step, _spec(step, n, work, args), work / f"{step}-{n}.log", env)
                report["measurements"][step].append({"n": n} | result)
        report["total_wall_s"] = time.perf_counter() - start
    report["machine"]["load_average_end"] = (
        list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    )
    report["fits"] = fit_all(report["measurements"])
    return report


if __name__ == "__main__":  # one measurement in a fresh process (measure)
    sys.exit(child_main(sys.argv[1:]))
