"""drift-bench scaling (drift/experiments/bench/scaling*.py): fits, extrapolation, the report
from its JSON, the input checks; end to end at tiny sizes (slow)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from drift.errors import DriftError
from drift.experiments.bench.scaling import STEPS, check_sizes
from drift.experiments.bench.scaling_fit import (
    NAVTEST_SCENES,
    NAVTRAIN_SCENES,
    PRIOR_CAP,
    capped_fit,
    fit_all,
    fit_quantity,
    linear_fit,
    power_fit,
    predict,
)
from drift.experiments.bench.scaling_report import build_scaling_report, write_scaling_report

SIZES = np.array([100.0, 300.0, 1000.0])


def test_fits_recover_the_laws_they_model() -> None:
    linear = linear_fit(SIZES, 5.0 + 0.4 * SIZES)
    assert linear["intercept"] == pytest.approx(5.0) and linear["slope"] == pytest.approx(0.4)
    power = power_fit(SIZES, 2.0 * SIZES**1.5)
    assert power["coefficient"] == pytest.approx(2.0) and power["exponent"] == pytest.approx(1.5)
    capped = capped_fit(SIZES, 1.0 + 1e-5 * SIZES**2)
    assert capped["slope"] == pytest.approx(1e-5)
    # beyond the cap the prior grows linearly: n · 4096 candidates, not n²
    assert predict("capped", capped, NAVTRAIN_SCENES) == pytest.approx(
        1.0 + 1e-5 * NAVTRAIN_SCENES * PRIOR_CAP
    )
    assert predict("power", power, 10_000) == pytest.approx(2.0 * 10_000**1.5)


def test_memory_that_does_not_grow_is_extrapolated_flat_and_time_linear() -> None:
    points = [{"n": int(n), "peak_rss_mb": 300.0 - 0.01 * n, "work_s": 20.0 + 0.1 * n}
              for n in SIZES]  # fmt: skip
    memory = fit_quantity("train", points, "peak_rss_mb")
    assert memory["preferred"] == "flat" and memory["extrapolated"]["flat"] == 299.0
    work = fit_quantity("build_train", points, "work_s")
    assert work["preferred"] == "linear"  # a power law (exponent < 1) would promise too little
    assert work["extrapolated"]["power"] < work["extrapolated"]["linear"]


def _measurement(step: str, n: int) -> dict:
    """A plausible measurement: a fixed cost plus a per-scene one; training superlinear."""
    common = {"n": n, "process_wall_s": 5.0 + 0.02 * n, "process_cpu_s": 4.0 + 0.02 * n,
              "peak_rss_mb": 400.0 + 0.1 * n, "load_average_before": 1.0}  # fmt: skip
    if step.startswith("build"):
        return common | {"work_s": 30.0 + 0.4 * n, "scenes": n, "candidates": 4 * n,
                         "curated": step == "build_test", "disk_mb": 0.2 * n}  # fmt: skip
    if step == "prior":
        return common | {"work_s": 0.5 + 2e-6 * n * n}
    if step == "train":
        return common | {"work_s": 10.0 + 0.05 * n, "epoch_s": 0.03 * n**1.3,
                         "stage_s": {"stage1_s": 0.01 * n, "stage2_s": 0.02 * n},
                         "steps_per_epoch": n // 32, "batch_size": 32, "threads": 1}  # fmt: skip
    return common | {"work_s": 1.0 + 0.005 * n, "predict_s": 0.1, "scenes": n, "workers": 2,
                     "agent": "constant_velocity"}  # fmt: skip


def _report() -> dict:
    measurements = {step: [_measurement(step, int(n)) for n in SIZES] for step in STEPS}
    return {
        "protocol": "drift-scaling-v1",
        "created": "2026-01-01T00:00:00+00:00",
        "machine": {
            "processor": "x86_64",
            "cpu_model": "Test CPU",
            "cpu_count": 2,
            "usable_cpus": 2,
            "load_average": [1.0, 1.0, 1.0],
            "python": "3.11",
            "numpy": "2",
            "load_average_end": [2.0, 2.0, 2.0],
        },  # fmt: skip
        "command_args": {
            "profile": "cpu",
            "overrides": [],
            "workers": 2,
            "threads": 1,
            "seed": 0,
            "sizes": [int(n) for n in SIZES],
            "steps": list(STEPS),
        },  # fmt: skip
        "measurements": measurements,
        "total_wall_s": 600.0,
        "fits": fit_all(measurements),
    }


def test_fit_all_extrapolates_each_quantity_to_its_split() -> None:
    fits = {(f["step"], f["quantity"]): f for f in _report()["fits"]}
    assert len(fits) == 10  # 5 times + 5 peak RSS
    build = fits[("build_train", "work_s")]
    assert build["target_scenes"] == NAVTRAIN_SCENES
    assert build["preferred"] == "linear"
    assert build["extrapolated"]["linear"] == pytest.approx(30.0 + 0.4 * NAVTRAIN_SCENES)
    assert build["shape"].startswith("sublinear")  # the fixed 30 s weighs at 100 scenes
    assert fits[("score", "work_s")]["target_scenes"] == NAVTEST_SCENES
    train = fits[("train", "epoch_s")]
    assert train["shape"].startswith("superlinear (exponent 1.30)")
    assert train["preferred"] == "power"  # growth per scene, fitted exactly by the power law
    assert fits[("train", "peak_rss_mb")]["preferred"] == "linear"
    prior = fits[("prior", "work_s")]
    assert prior["preferred"] == "capped"
    assert prior["extrapolated"]["capped"] == pytest.approx(
        0.5 + 2e-6 * NAVTRAIN_SCENES * PRIOR_CAP, rel=1e-6
    )
    # the fixed 0.5 s hides the n² term at these sizes: a power law fitted there (exponent
    # < 1) would promise far less than the candidates cost
    assert prior["extrapolated"]["power"] < 0.1 * prior["extrapolated"]["capped"]


def test_report_rederives_from_its_json(tmp_path: Path) -> None:
    written = write_scaling_report(_report(), tmp_path / "scaling.md")
    names = sorted(p.relative_to(tmp_path).as_posix() for p in written)
    assert names == ["figures/scaling.png", "scaling.csv", "scaling.json", "scaling.md",
                     "scaling.tex"]  # fmt: skip
    text = (tmp_path / "scaling.md").read_text()
    assert "Test CPU, 2 of 2 CPUs usable" in text
    assert "drift-bench scaling --sizes 100,300,1000 --profile cpu" in text
    assert "navtrain (103,288)" in text and "navtest (12,146)" in text
    assert text.count("| build_train |") == 3
    assert "## Where the curve is not linear, and why" in text
    again = build_scaling_report(tmp_path / "scaling.json", tmp_path / "again")
    for path in again:
        if path.suffix != ".png":
            assert path.read_bytes() == (tmp_path / path.name).read_bytes()
    assert json.loads((tmp_path / "scaling.json").read_text())["fits"]


@pytest.mark.parametrize(
    "sizes, steps",
    [([10, 20], STEPS), ([10, 20, 50], STEPS), ([0, 10, 100], STEPS),
     ([10, 30, 100], ("score",)), ([10, 30, 100], ("train",)), ([10, 30, 100], ("bogus",))],
)  # fmt: skip
def test_bad_sizes_or_steps_are_refused(sizes: list[int], steps: tuple[str, ...]) -> None:
    with pytest.raises(DriftError):
        check_sizes(sizes, steps)


def test_sizes_are_sorted_and_distinct() -> None:
    assert check_sizes([100, 10, 30, 10], STEPS) == [10, 30, 100]


@pytest.mark.slow
def test_end_to_end_at_tiny_sizes(tmp_path: Path) -> None:
    """Every step in its own process at 10 / 20 / 100 scenes of one small network (smoke
    profile, batch 4, curation off so the test build keeps every candidate)."""
    from drift.cli.bench import main

    out = tmp_path / "scaling.md"
    tiny = ["train.batch_size=4", "data.synth.networks=[bs3d]", "data.synth.shard_size=10",
            "data.synth.sim_duration_s=100", "data.synth.warmup_s=30",
            "data.curation.enabled=false"]  # fmt: skip
    argv = ["scaling", "--sizes", "10,20,100", "--profile", "smoke", "--out", str(out)]
    assert main(argv + [a for o in tiny for a in ("--set", o)]) == 0
    report = json.loads(out.with_suffix(".json").read_text())
    for step in STEPS:
        points = report["measurements"][step]
        assert [p["n"] for p in points] == [10, 20, 100]
        assert all(p["peak_rss_mb"] > 50 and p["work_s"] > 0 for p in points)
    assert [p["scenes"] for p in report["measurements"]["build_train"]] == [10, 20, 100]
    assert [p["scenes"] for p in report["measurements"]["score"]] == [10, 20, 100]
    epochs = [p["steps_per_epoch"] for p in report["measurements"]["train"]]
    assert epochs == [2, 5, 25]  # ⌊n / 4⌋
    assert all(math.isfinite(f["extrapolated"][f["preferred"]]) for f in report["fits"])
    assert (tmp_path / "figures" / "scaling.png").stat().st_size > 10_000
