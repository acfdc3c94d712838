"""An experiment as drift-report reads it: the grid's cells, their seeds' per-scene scores and
run metadata, from run directories only (never memory)."""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drift.errors import DriftError

# paper Tables I and IV: v1 columns in the paper's order (navsim.md §5.3 names)
V1_COLUMNS = (
    ("NC", "no_at_fault_collisions"),
    ("DAC", "drivable_area_compliance"),
    ("EP", "ego_progress"),
    ("TTC", "time_to_collision_within_bound"),
    ("Comf.", "comfort"),
)
# paper Table II: v2 columns in the paper's order
V2_COLUMNS = (
    ("NC", "no_at_fault_collisions"),
    ("DAC", "drivable_area_compliance"),
    ("DDC", "driving_direction_compliance"),
    ("TLC", "traffic_light_compliance"),
    ("EP", "ego_progress"),
    ("TTC", "time_to_collision_within_bound"),
    ("LK", "lane_keeping"),
    ("HC", "history_comfort"),
    ("EC", "two_frame_extended_comfort"),
)
SCORE_FILES = {"pdms": "scores_pdms.csv", "epdms": "scores_epdms.csv"}
# per-scene proposal diagnostics of a grid with ``proposals: true`` (drift/scoring/proposals.py),
# read as one more "metric" of a cell: scores["proposals"][seed][token] = {column: value}
PROPOSALS = ("proposals", "proposals.csv")
# per-scene closed-loop episodes of a grid with ``closed_loop`` (drift/closed_loop/run.py), one
# more "metric" per mode: scores["closed_loop_reactive"][seed][token] = {column: value}
CLOSED_LOOP = ("closed_loop", "episodes.csv")
CLOSED_LOOP_MODES = ("reactive", "log-replay")
TEXT_COLUMNS = ("end_reason",)  # not numbers: left out of the per-scene rows


def closed_loop_metric(mode: str) -> str:
    return f"closed_loop_{mode}"


def _value(text: str) -> float:
    """A CSV cell as a number: empty / nan → NaN, a flag written as True / False → 1 / 0."""
    if text in ("", "nan"):
        return math.nan
    flags = {"true": 1.0, "false": 0.0}
    return flags[text.lower()] if text.lower() in flags else float(text)


# ---- reading run directories -------------------------------------------------------------------
def read_scores(path: Path) -> dict[str, dict[str, float]]:
    """token → {column: value, "score": value} from a drift-eval CSV (average row dropped)."""
    out: dict[str, dict[str, float]] = {}
    with open(path, newline="") as handle:
        for row in csv.DictReader(handle):
            token = row["token"]
            if token.startswith("average"):
                continue
            out[token] = {k: _value(v) for k, v in row.items()
                          if k not in ("", "token", "valid", *TEXT_COLUMNS)}  # fmt: skip
    return out


@dataclass
class CellRuns:
    """One grid cell over its training seeds."""

    name: str
    label: str
    privileged: bool
    x: Any
    summaries: dict[int, dict] = field(default_factory=dict)
    records: dict[int, dict] = field(default_factory=dict)
    scores: dict[str, dict[int, dict[str, dict[str, float]]]] = field(default_factory=dict)

    @property
    def seeds(self) -> list[int]:
        return sorted(self.summaries)

    @property
    def fixed(self) -> bool:
        """A reference agent: scored once, the same whatever the training seed."""
        return any(r.get("agent") is not None for r in self.records.values())

    def seed_scores(self, metric: str, tokens: list[str]) -> dict[int, np.ndarray]:
        """seed → (scenes,) scores over ``tokens``."""
        runs = self.scores.get(metric, {})
        return {s: np.array([runs[s][t]["score"] for t in tokens], float) for s in sorted(runs)}

    def budget(self) -> dict[str, int] | None:
        """The training budget recorded by drift-ablate (cell.json), if every seed has one."""
        budgets = [r.get("budget") for r in self.records.values()]
        return budgets[0] if budgets and all(b == budgets[0] for b in budgets) else None

    def per_scene(self, metric: str, tokens: list[str]) -> np.ndarray:
        """(scenes,) score per token, averaged over the training seeds."""
        runs = self.scores.get(metric, {})
        return np.mean([[runs[s][t]["score"] for t in tokens] for s in sorted(runs)], axis=0)

    def metric_mean(self, metric: str, column: str = "score") -> float:
        """Mean over seeds of each seed's scene mean (NaN-aware: EC is NaN without a predecessor)."""
        runs = self.scores.get(metric, {})
        values = [np.nanmean([r[column] for r in runs[s].values()]) for s in sorted(runs)]
        return float(np.mean(values)) if values else math.nan


@dataclass
class Experiment:
    root: Path
    name: str
    record: dict
    cells: list[CellRuns]

    @property
    def grid(self) -> dict:
        return self.record["grid"]

    @property
    def kind(self) -> str:
        return self.grid.get("kind", "ablation")

    @property
    def reference(self) -> CellRuns | None:
        name = self.grid.get("reference")
        return next((c for c in self.cells if c.name == name and c.summaries), None)

    def done_cells(self) -> list[CellRuns]:
        return [c for c in self.cells if c.summaries]


def load_experiment(root: str | Path) -> Experiment:
    """An experiment folder written by drift-ablate (grid.json + cells)."""
    root = Path(root)
    record_path = root / "grid.json"
    if not record_path.exists():
        raise DriftError(f"{root}: no grid.json; not an experiment folder written by drift-ablate")
    record = json.loads(record_path.read_text())
    cells = []
    for entry in record["grid"]["cells"]:
        cell = CellRuns(
            name=entry["name"],
            label=str(entry.get("label", entry["name"])),
            privileged=bool(entry.get("privileged", False)),
            x=entry.get("x"),
        )
        seed_dirs = [d for d in (root / cell.name).glob("seed_*") if d.name[5:].isdigit()]
        for seed_dir in sorted(seed_dirs, key=lambda d: int(d.name[5:])):
            summary_path = seed_dir / "summary.json"
            if not summary_path.exists():
                continue  # not done (or interrupted): reported as missing
            seed = int(seed_dir.name.split("_", 1)[1])
            summary = json.loads(summary_path.read_text())
            cell.summaries[seed] = summary
            record_file = seed_dir / "cell.json"
            cell.records[seed] = json.loads(record_file.read_text()) if record_file.exists() else {}
            split = summary.get("split", record["grid"].get("split", "test"))
            for metric, filename in SCORE_FILES.items():
                path = seed_dir / "scores" / split / filename
                if path.exists():
                    cell.scores.setdefault(metric, {})[seed] = read_scores(path)
            folder, filename = PROPOSALS
            path = seed_dir / folder / split / filename
            if path.exists():
                cell.scores.setdefault(folder, {})[seed] = read_scores(path)
            folder, filename = CLOSED_LOOP
            for mode in CLOSED_LOOP_MODES:
                path = seed_dir / folder / mode / filename
                if path.exists():
                    metric = closed_loop_metric(mode)
                    cell.scores.setdefault(metric, {})[seed] = read_scores(path)
        cells.append(cell)
    return Experiment(root, root.name, record, cells)


def common_tokens(cells: list[CellRuns], metric: str) -> list[str]:
    sets = [set(runs) for c in cells for runs in c.scores.get(metric, {}).values()]
    if not sets:
        return []
    first = next(iter(cells[0].scores.get(metric, {}).values()), {})
    shared = set.intersection(*sets)
    return [t for t in first if t in shared]
