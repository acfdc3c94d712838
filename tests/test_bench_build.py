"""drift-bench build (drift/experiments/bench/build.py) and the build's stage timers
(drift/data/stages.py): the command runs at tiny size, its stage shares add up, and the stages
it reports are the ones the build went through."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from drift.cli.bench import main
from drift.data import stages
from drift.errors import DriftError

TINY = [
    "--profile", "smoke", "--set", "data.curation.metric_cache=false",
    "--set", "data.synth.networks=[bs3d]", "--set", "data.synth.shard_size=4",
    "--set", "data.synth.sim_duration_s=60", "--set", "data.synth.warmup_s=30",
]  # fmt: skip


def test_stage_timer_adds_and_resets() -> None:
    stages.take()
    with stages.stage("render"):
        pass
    with stages.stage("render"):
        pass
    first = stages.take()
    assert set(first) == set(stages.STAGES)
    assert first["render"] > 0 and first["simulate"] == 0
    assert stages.take()["render"] == 0  # take() reset it
    total = {"render": 1.0}
    stages.add(total, {"render": 0.5, "write": 2.0})
    assert total == {"render": 1.5, "write": 2.0}
    with pytest.raises(KeyError):
        with stages.stage("no-such-stage"):
            pass


def test_bench_build_tiny(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """8 test-split scenes of bs3d in two shards, one process: the printed report and its JSON."""
    report_path = tmp_path / "build.json"
    args = ["build", "--scenes", "8", "--split", "test", "--json", str(report_path), *TINY]
    assert main(args) == 0
    out = capsys.readouterr().out
    report = json.loads(report_path.read_text())
    assert report["scenes"] == 8 and report["shards"] == 2 and report["simulations"] >= 2
    assert sum(report["stage_share"].values()) == pytest.approx(1.0, abs=1e-9)
    seconds = report["stage_s"]
    for name in ("setup", "simulate", "select", "cut", "render", "write"):
        assert seconds[name] > 0, name
    assert seconds["curate"] == 0 and not report["curated"]  # metric_cache=false: no hook
    assert seconds["simulate"] == max(seconds.values())  # SUMO is the bulk of a build
    assert report["staged_s"] <= report["wall_s"]  # one process: stages are parts of the wall
    assert report["scenes_per_s"] == pytest.approx(8 / report["wall_s"])
    assert report["peak_rss_mb"]["self"] > 0
    for name in stages.STAGES:
        assert name in out
    assert report["content_hash"] in out and "scenes/s" in out


def test_bench_build_refuses_zero_scenes() -> None:
    with pytest.raises(DriftError, match="at least 1"):
        main(["build", "--scenes", "0", "--split", "train", *TINY])
