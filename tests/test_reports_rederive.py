"""Every committed table is rebuilt byte for byte from committed data (issue 12, item 4).

Experiment tables from their per-scene scores (``reports/data/<name>.json.xz``, written by
drift-report), drift-bench tables from their JSON (``reports/latency_bench-<profile>.json``,
``reports/scaling.json``): a table edited by hand, or left stale by a change of the report code,
fails here."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from drift.experiments.bench.scaling_report import build_scaling_report
from drift.experiments.report.bench import build_bench_report
from drift.experiments.report.build import build_report_from_data
from drift.experiments.report.sweeps import build_sweeps_report_from_data, read_sweeps_data

REPORTS = Path(__file__).resolve().parents[1] / "reports"
TABLES = sorted(REPORTS.glob("*.md"))


def test_reports_has_tables() -> None:
    assert TABLES, f"no committed tables in {REPORTS}"


@pytest.mark.parametrize("table", TABLES, ids=[t.stem for t in TABLES])
def test_committed_table_is_rederivable(table: Path, tmp_path: Path) -> None:
    name = table.stem
    if name.startswith("latency_bench-"):
        source = REPORTS / f"{name}.json"
        assert source.exists(), f"{table.name}: its drift-bench file {source.name} is not committed"
        written = build_bench_report([source], tmp_path)
    elif name.startswith("scaling"):
        source = REPORTS / f"{name}.json"
        assert source.exists(), (
            f"{table.name}: its drift-bench scaling file {source.name} is not committed"
        )
        written = build_scaling_report(source, tmp_path)
    else:
        source = REPORTS / "data" / f"{name}.json.xz"
        assert source.exists(), (
            f"{table.name}: no per-scene data {source.relative_to(REPORTS)}; regenerate it with "
            "drift-report --runs RUNS --out reports"
        )
        sweeps = read_sweeps_data(source) if name == "sweeps" else None  # drift-report --sweeps
        written = (
            build_report_from_data(source, tmp_path)
            if sweeps is None
            else build_sweeps_report_from_data(sweeps, tmp_path)
        )
    rebuilt = {p.name: p.read_bytes() for p in written}
    for suffix in (".md", ".tex", ".csv"):
        committed = REPORTS / f"{name}{suffix}"
        assert committed.exists(), f"{committed.name} missing beside {table.name}"
        assert rebuilt[committed.name] == committed.read_bytes(), (
            f"{committed.name} differs from what drift-report builds from {source.name}: "
            "edited by hand or stale; regenerate it"
        )
    for link in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", table.read_text()):
        assert (REPORTS / link).exists(), f"{table.name} links a missing figure {link}"


def test_every_data_file_has_its_table() -> None:
    for data in sorted((REPORTS / "data").glob("*.json.xz")):
        assert (REPORTS / data.name.removesuffix(".json.xz")).with_suffix(".md").exists(), data
