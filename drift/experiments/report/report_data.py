"""The per-scene scores behind a committed table: ``reports/data/<experiment>.json.xz``.

drift-report writes, for each experiment, everything its tables are computed from (the grid
record, each cell's summaries, the parts of its cell.json a table reads, and the per-scene
scores of every seed in the columns the tables use) into one xz-compressed JSON file, then builds
the tables from that file, never from the run directories directly. So
``drift-report --from-data reports/data`` rebuilds every committed table byte for byte on any
machine, without the runs, and a test checks it (tests/test_reports_rederive.py): a table can
no longer be edited by hand or go stale unseen.

Reading the file runs no code: JSON through the standard parser, xz through ``lzma``.
"""

from __future__ import annotations

import json
import lzma
import math
from pathlib import Path
from typing import Any

from drift.errors import DriftError

FORMAT = "drift-report-data-v1"
SUFFIX = ".json.xz"
# the cell.json fields a table reads (the rest names local paths and is left out)
RECORD_KEYS = ("agent", "budget", "seed", "split")
ENVIRONMENT_KEYS = ("git_sha", "device", "cpu_count")


def _score_columns() -> dict[str, tuple[str, ...]]:
    from drift.experiments.report.experiment import V1_COLUMNS, V2_COLUMNS

    return {
        "pdms": tuple(c for _, c in V1_COLUMNS) + ("score",),
        "epdms": tuple(c for _, c in V2_COLUMNS) + ("score",),
    }


def _number(value: float) -> float | None:
    return None if math.isnan(value) else value  # JSON has no NaN; null is NaN here


def _json_safe(value: Any) -> Any:
    """A summary.json value with every NaN / inf as null: a cell's summary may hold NaN (the
    proposal diagnostics of K = 1 have no pairwise distance), which strict JSON cannot."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_safe(v) for v in value]
    return value


def experiment_data(experiment: Any, figures: list[str]) -> dict[str, Any]:
    """The report data of a loaded :class:`~drift.experiments.report.Experiment`."""
    columns = _score_columns()
    tokens: list[str] = []
    position: dict[str, int] = {}
    cells = []
    for cell in experiment.cells:
        seeds: dict[str, Any] = {}
        for seed in cell.seeds:
            record = cell.records.get(seed, {})
            kept = {k: record[k] for k in RECORD_KEYS if k in record}
            env = record.get("environment", {})
            kept["environment"] = {k: env[k] for k in ENVIRONMENT_KEYS if k in env}
            scores: dict[str, Any] = {}
            for metric, runs in cell.scores.items():
                if seed not in runs:
                    continue
                rows = runs[seed]
                for token in rows:
                    if token not in position:
                        position[token] = len(tokens)
                        tokens.append(token)
                index = [position[t] for t in rows]
                # the scorer's columns a table uses; every column of the proposal diagnostics
                kept_columns = columns.get(metric) or tuple(next(iter(rows.values()), {}))
                entry: dict[str, Any] = {
                    c: [_number(rows[t].get(c, math.nan)) for t in rows] for c in kept_columns
                }
                if index != list(range(len(index))):  # the run's own order, kept exactly
                    entry["index"] = index
                scores[metric] = entry
            seeds[str(seed)] = {
                "summary": _json_safe(cell.summaries[seed]),
                "record": kept,
                "scores": scores,
            }
        cells.append({"name": cell.name, "seeds": seeds})
    return {
        "format": FORMAT,
        "name": experiment.name,
        "record": experiment.record,
        "figures": list(figures),
        "tokens": tokens,
        "cells": cells,
    }


def write_experiment_data(data: dict[str, Any], path: str | Path) -> Path:
    """Atomic, deterministic (sorted keys, no timestamps in xz)."""
    from drift.data.atomic import atomic_write_bytes

    text = json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False)
    path = Path(path)
    atomic_write_bytes(path, lzma.compress(text.encode(), preset=9 | lzma.PRESET_EXTREME))
    return path


def read_report_file(path: str | Path, rewrite: str = "drift-report --runs RUNS") -> Any:
    """The decoded JSON of any report data file (experiments, sweeps); ``rewrite`` names the
    command that writes it again, for the error."""
    path = Path(path)
    try:
        return json.loads(lzma.decompress(path.read_bytes()))
    except FileNotFoundError:
        raise DriftError(f"{path}: no such report data file") from None
    except (OSError, lzma.LZMAError, ValueError) as exc:
        raise DriftError(
            f"{path}: not a readable report data file ({type(exc).__name__}); rewrite it with "
            f"{rewrite}"
        ) from None


def read_experiment_data(path: str | Path) -> dict[str, Any]:
    data = read_report_file(path)
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise DriftError(f"{path}: not a {FORMAT} file; rewrite it with drift-report --runs RUNS")
    return data


def load_experiment_data(data: dict[str, Any], root: Path) -> tuple[Any, list[str]]:
    """An Experiment (as report.load_experiment gives) and its figure paths, from report data."""
    from drift.experiments.report.experiment import CellRuns, Experiment

    tokens = data["tokens"]
    stored = {c["name"]: c["seeds"] for c in data["cells"]}
    cells = []
    for entry in data["record"]["grid"]["cells"]:
        cell = CellRuns(
            name=entry["name"],
            label=str(entry.get("label", entry["name"])),
            privileged=bool(entry.get("privileged", False)),
            x=entry.get("x"),
        )
        for seed_text, run in sorted(stored.get(cell.name, {}).items(), key=lambda i: int(i[0])):
            seed = int(seed_text)
            cell.summaries[seed] = run["summary"]
            cell.records[seed] = run["record"]
            for metric, entry_scores in run["scores"].items():
                values = {c: v for c, v in entry_scores.items() if c != "index"}
                count = len(next(iter(values.values()))) if values else 0
                index = entry_scores.get("index", range(count))
                cell.scores.setdefault(metric, {})[seed] = {
                    tokens[i]: {
                        c: math.nan if v[k] is None else float(v[k]) for c, v in values.items()
                    }
                    for k, i in enumerate(index)
                }
        cells.append(cell)
    return Experiment(root, data["name"], data["record"], cells), list(data["figures"])


def find_experiment_data(folder: str | Path) -> list[Path]:
    return sorted(Path(folder).glob(f"*{SUFFIX}"))
