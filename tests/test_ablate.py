"""Grids end to end: real training at tiny size, real scoring, real CLI calls and kills."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from drift.data.cache import SceneCache
from drift.experiments.grid.grid import load_grid
from tests.conftest import in_process

ROOT = Path(__file__).resolve().parents[1]
GRIDS = sorted(p.stem for p in (ROOT / "ablations").glob("*.yaml"))
TINY = ["train.batch_size=8", "train.limit_train_batches=2", "train.log_every_n_steps=1"]


def ablate(runs: Path, train: Path, test: Path, *extra: str, grid: str = "component_table",
           timeout: int = 600) -> subprocess.CompletedProcess:  # fmt: skip
    return subprocess.run(ablate_command(runs, train, test, *extra, grid=grid),
                          capture_output=True, text=True, timeout=timeout)  # fmt: skip


def ablate_command(runs: Path, train: Path, test: Path, *extra: str, grid: str) -> list[str]:
    return [
        sys.executable, "-m", "drift.cli.ablate", "--grid", grid, "--profile", "smoke",
        "--train-scenes", str(train), "--test-scenes", str(test), "--runs", str(runs / "runs"),
        "--reports", str(runs / "reports"), "--no-progress", *[f"--set={o}" for o in TINY],
        *extra,
    ]  # fmt: skip


@pytest.mark.parametrize("name", GRIDS)
def test_every_grid_resolves(name: str, tmp_path: Path) -> None:
    """Every shipped grid parses and every cell's config (train + inference) is valid."""
    from drift.experiments.grid.ablate import plan_tasks

    grid = load_grid(name)
    assert grid.cells and len({c.name for c in grid.cells}) == len(grid.cells)
    tasks = plan_tasks(grid, "smoke", [0], [], tmp_path)
    assert len(tasks) == len(grid.cells)
    assert not any(tmp_path.iterdir())  # planning writes nothing


def test_component_table_cells_share_training(tmp_path: Path, drt_cache: SceneCache) -> None:
    """Table IV: five rows, four trainings (mean of 48 reuses the full model's checkpoint)."""
    from drift.experiments.grid.ablate import plan_tasks
    from drift.experiments.runs import train_run_dir

    tasks = plan_tasks(load_grid("component_table"), "smoke", [0], [], tmp_path)
    runs = {t.cell.name: train_run_dir(tmp_path, t.cfg, drt_cache.root) for t in tasks}
    assert runs["mean48"] == runs["full"]
    assert len(set(runs.values())) == 4


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("name: x\ncells: []\n", "non-empty list"),
        ("name: x\ncells:\n  - {name: a, trian: [a=b]}\n", "unknown key(s) trian"),
        ("name: x\ncells:\n  - {name: a}\n  - {name: a}\n", "duplicate cell name"),
        ("name: x\ncells:\n  - {name: a, from: b}\n", "names no cell"),
        ("name: x\ncells:\n  - {name: a, train: [model.nope=1]}\n", "cell 'a'"),
        ("name: x\ncells:\n  - {name: a, agent: nobody}\n", "unknown agent"),
        ("name: x\nkind: wrong\ncells:\n  - {name: a}\n", "kind 'wrong'"),
        (
            "name: x\nclosed_loop: {scenes: 3, select: random}\ncells:\n  - {name: a}\n",
            "closed_loop.select: one of first, spread",
        ),
    ],
)
def test_bad_grid_is_one_line_exit_2(
    text: str,
    message: str,
    tmp_path: Path,
    drt_cache: SceneCache,
    scored_cache: Path,
    capsys: pytest.CaptureFixture,
) -> None:
    """drift-ablate's main in this process (the exit code and stderr line are the command's;
    a subprocess would only add its start-up)."""
    from drift.cli import run
    from drift.cli.ablate import main

    grid = tmp_path / "bad.yaml"
    grid.write_text(text)
    argv = ablate_command(tmp_path, drt_cache.root, scored_cache, grid=str(grid))[3:]
    code = run(main, argv)
    stderr = capsys.readouterr().err
    assert code == 2, stderr[-2000:]
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in stderr
    assert not (tmp_path / "runs").exists()  # nothing written


def test_component_table_end_to_end(
    tmp_path: Path, drt_cache: SceneCache, scored_cache: Path
) -> None:
    """drift-ablate with 2 workers writes Table IV (five rows, NAVSIM columns, intervals)."""
    result = ablate(tmp_path, drt_cache.root, scored_cache, "--jobs", "2")
    assert result.returncode == 0, result.stderr[-3000:]
    report = (tmp_path / "reports" / "component_table-smoke.md").read_text()
    header = ("| Variant | Epochs (s1 + s2) | Encoder epochs | NC | DAC | EP | TTC | Comf. | PDMS "
              "| 95% CI | Δ PDMS [95% CI] |")  # fmt: skip
    assert header in report
    # each row's budget: the encoder trains for the stage-2 epochs in every row (issue 12 F)
    assert "| Full DRIFT | 1 + 2 | 2 |" in report and "| w/o Decoder | 0 + 2 | 2 |" in report
    for label in ("Full DRIFT", "Mean of 48 proposals", "w/o Road", "w/o Decoder |",
                  "w/o Decoder and Road"):  # fmt: skip
        assert f"| {label}" in report
    assert "| Full DRIFT |" in report and "reference" in report
    for key in ("profile: smoke", "split: test", "scenes: 12", "seeds: 0", "git SHA:",
                "hardware:", "epochs (stage 1 + stage 2): 0+2, 1+2"):  # fmt: skip
        assert key in report
    tex = (tmp_path / "reports" / "component_table-smoke.tex").read_text()
    assert "\\toprule" in tex and "\\bottomrule" in tex and "Full DRIFT" in tex
    shared = tmp_path / "runs" / "_train" / "smoke"  # <data key>/<config hash>/seed_0
    trained = list(shared.glob("*/*/seed_0/checkpoints/model.pt"))
    assert len(trained) == 4  # no model trained twice, even with two workers
    for run in trained:  # each trained once: no resumed attempt in its logs
        assert not list(run.parents[1].glob("logs/*resume*"))
    # w/o Road waited for Full's stage 1 and adopted it (road is a stage-2 loss)
    adopted = [json.loads((r.parents[1] / "train_time.json").read_text()) for r in trained]
    assert sum("stage1_from" in t for t in adopted) == 1
    # drift-report rebuilds the same tables from the run directories alone (its main, here)
    again = in_process(
        "drift.cli.report", "--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "again"),
        "--no-figures",
    )  # fmt: skip
    assert again.returncode == 0, again.stderr[-2000:]
    rebuilt = (tmp_path / "again" / "component_table-smoke.md").read_text()
    assert rebuilt.split("![")[0].rstrip() == report.split("![")[0].rstrip()


def _scores(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): p.read_text()
        for p in sorted(root.glob("*/seed_*/scores/test/scores_*.csv"))
    }


@pytest.mark.slow  # ~1 min; test_train::test_resume_after_kill keeps a kill-and-resume test in CI
def test_killed_grid_resumes_to_the_same_results(
    tmp_path: Path, drt_cache: SceneCache, scored_cache: Path
) -> None:
    """SIGKILL while the second model trains; the rerun keeps the finished cells (untouched),
    completes the interrupted one, and every score equals an uninterrupted run's. The second
    model (w/o Road) adopts the first one's stage 1, which equals training it alone."""
    from drift.config import load_config
    from drift.experiments.runs import train_run_dir
    from drift.train.run import train

    grid = tmp_path / "grid.yaml"
    grid.write_text(
        "name: kill\nkind: ablation\nreference: full\ncells:\n"
        "  - {name: full, label: Full}\n"
        "  - {name: mean48, label: Mean, from: full, inference: [model.aggregator.name=mean]}\n"
        "  - {name: no_road, label: w/o Road, train: [losses.road.enabled=false]}\n"
    )
    extra = ["--jobs", "1", "--set=train.stage2_epochs=4"]
    straight = tmp_path / "straight"
    done = ablate(straight, drt_cache.root, scored_cache, *extra, grid=str(grid))
    assert done.returncode == 0, done.stderr[-3000:]

    killed = tmp_path / "killed"
    cfg = load_config("smoke", [*TINY, "train.stage2_epochs=4", "losses.road.enabled=false"])
    run_dir = train_run_dir(killed / "runs", cfg, drt_cache.root)
    second = run_dir / "checkpoints" / "stage2" / "last.ckpt"
    command = ablate_command(killed, drt_cache.root, scored_cache, *extra, grid=str(grid))
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while not second.exists() and time.time() < deadline and process.poll() is None:
        time.sleep(0.02)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    experiment = killed / "runs" / "kill-smoke"
    finished = experiment / "full" / "seed_0" / "summary.json"
    assert finished.exists() and not (experiment / "no_road" / "seed_0" / "summary.json").exists()
    stamp = finished.stat().st_mtime_ns
    resumed = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert finished.stat().st_mtime_ns == stamp  # not recomputed
    run = second.parents[2]
    assert list(run.glob("logs/stage2-resume*"))  # resumed, not restarted
    assert _scores(experiment) == _scores(straight / "runs" / "kill-smoke")
    assert len(_scores(experiment)) == 6
    # stage 1 adopted from Full (road is a stage-2 loss) and equal to training it alone
    assert "stage1_from" in json.loads((run / "train_time.json").read_text())
    train(cfg, tmp_path / "alone", drt_cache.root, progress=False)
    adopted = torch.load(run / "checkpoints" / "stage1" / "weights.pt", weights_only=True)
    alone = torch.load(tmp_path / "alone" / "checkpoints" / "stage1" / "weights.pt",
                       weights_only=True)  # fmt: skip
    assert all(torch.equal(adopted[k], alone[k]) for k in alone)


def test_paired_bootstrap() -> None:
    from drift.experiments.report.tables import paired_bootstrap

    rng = np.random.default_rng(1)
    reference = rng.uniform(0, 1, 500)
    diff, low, high = paired_bootstrap(reference + 0.05, reference)
    assert diff == pytest.approx(0.05) and low == pytest.approx(0.05) == high  # no spread
    row = reference + rng.normal(0.02, 0.1, 500)
    diff, low, high = paired_bootstrap(row, reference)
    se = np.std(row - reference, ddof=1) / np.sqrt(500)
    assert low < diff < high
    assert (high - low) == pytest.approx(2 * 1.96 * se, rel=0.1)  # ≈ the normal interval
    # pairing: a shared per-scene difficulty does not widen the interval
    unpaired = rng.permutation(row)
    assert high - low < np.ptp(paired_bootstrap(unpaired, reference)[1:]) / 2


def test_report_lists_missing_cells(tmp_path: Path) -> None:
    from drift.experiments.report.build import build_report

    experiment = tmp_path / "runs" / "x"
    experiment.mkdir(parents=True)
    record = {"grid": {"name": "x", "kind": "ablation", "reference": "a",
                       "cells": [{"name": "a", "label": "A"}]},
              "profile": "smoke", "seeds": [0], "overrides": []}  # fmt: skip
    (experiment / "grid.json").write_text(json.dumps(record))
    paths = build_report(experiment, tmp_path / "reports")
    text = next(p for p in paths if p.suffix == ".md").read_text()
    assert "Not done yet (no summary.json): A." in text


@pytest.fixture(scope="module")
def shared(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One run directory for the grids below: their cells share Full DRIFT's training run."""
    return tmp_path_factory.mktemp("grids")


@pytest.fixture(scope="module")
def train60(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """60 train scenes of Berlin: enough distinct experts for the diffusion baseline's 48
    K-means anchors."""
    from tests.conftest import build_tiny

    out = tmp_path_factory.mktemp("cache") / "train"
    build_tiny(out, split="train", count=60, networks=["DRT"], shard_size=30,
               sim_duration_s=150.0)  # fmt: skip
    return out


@pytest.mark.slow  # every grid, ~3 min; CI runs the component_table grid after the tests
@pytest.mark.parametrize(
    ("grid", "expect"),
    [
        ("robustness", ["| PDMS | ", "(best)", "(worst)", "avg. of 10 seeds", "| EPDMS |"]),
        ("alpha_mix", ["| 0.5:32 + 0.9:16 (paper) |", "| 0.2:16 + 0.5:16 + 0.9:16 |"]),
        ("proposal_count", ["| 1 |", "| 96 |", "Δ PDMS"]),
        (
            "main_table",
            [
                "| Human (log replay) † |",
                "| PDM-Closed † |",
                "| Constant velocity |",
                "| Ego Status MLP |",
                "| Truncated diffusion (DiffusionDrive-style) |",
                "| DRIFT | ",
                "| DDC | TLC |",
            ],
        ),  # fmt: skip
        (
            "proposal_diagnostics",
            [
                "Proposal diagnostics: every proposal scored",
                "| DRIFT | 48 |",
                "| Truncated diffusion (DiffusionDrive-style) |",
                "diversity per α group",
            ],
        ),  # fmt: skip
        (
            "perception_ladder",
            ["| Ego Status MLP (no perception) |", "| DRIFT, privileged BEV encoder † |"],
        ),  # fmt: skip
        (
            "latency",
            [
                "Module median (ms)",
                "| DRIFT (48 proposals, 1 pass) | 48 |",
                "| Truncated diffusion (2 steps) | 48 |",
            ],
        ),  # fmt: skip
    ],
)
def test_shipped_grids_end_to_end(
    grid: str, expect: list[str], shared: Path, train60: Path, scored_cache: Path
) -> None:
    """Every other shipped grid runs at tiny size and its report has the paper's rows."""
    result = ablate(shared, train60, scored_cache, "--jobs", "1", grid=grid)
    assert result.returncode == 0, result.stderr[-3000:]
    report = (shared / "reports" / f"{grid}-smoke.md").read_text()
    for text in expect:
        assert text in report, (text, report)
    assert "Not done yet" not in report
    if grid in ("alpha_mix", "proposal_count"):
        assert (shared / "reports" / "figures" / f"{grid}-smoke_pdms.png").stat().st_size > 0
    if grid in ("alpha_mix", "proposal_count", "proposal_diagnostics"):
        assert "every proposal scored" in report
    if grid not in ("main_table", "proposal_diagnostics", "perception_ladder"):
        # inference-only grids reuse Full DRIFT's training run
        trained = {json.loads(p.read_text())["train_run"]
                   for p in (shared / "runs" / f"{grid}-smoke").glob("*/seed_0/cell.json")}  # fmt: skip
        assert len(trained) == (3 if grid == "latency" else 1)
