"""Grids (``ablations/*.yaml``): named cells of config overrides, the paper's rows.

A grid file::

    name: component_table
    title: Component ablation (paper Table IV)
    kind: ablation          # ablation | comparison | robustness | sweep | latency (report layout)
    reference: full         # rows get a paired bootstrap interval of their difference to it
    split: test             # the split every cell is scored on
    proposals: true         # also diagnose every cell's proposals (drift/scoring/proposals.py)
    closed_loop: {modes: [reactive], seconds: 15, scenes: 50, select: spread}   # drive in SUMO too
    cells:
      - {name: full, label: Full DRIFT}
      - {name: mean48, label: Mean of 48 proposals, from: full,
         inference: [model.aggregator.name=mean]}
      - {name: no_road, label: w/o Road, train: [losses.road.enabled=false]}

Cell keys: ``name`` (folder name), ``label`` (row label), ``train`` (overrides of the trained
model), ``from`` (take another cell's ``train``: an inference-only variant of that model),
``inference`` (overrides applied at prediction only: aggregator, α mix, counts), ``predict_seed``
(the proposal noise seed, paper Table III), ``agent`` (a registered reference agent instead of a
trained model), ``privileged`` (a reference row that sees what a planner cannot: human, PDM-Closed),
``latency`` (time the model instead of scoring it), ``x`` (the swept value a figure plots).
Cells that resolve to the same training config share one training run (drift/experiments/runs.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from drift.errors import ConfigError
from drift.names import path_name

KINDS = ("ablation", "comparison", "robustness", "sweep", "latency")
GRID_KEYS = {
    "name", "title", "kind", "reference", "split", "cells", "paper_table", "x_label", "proposals",
    "closed_loop",
}  # fmt: skip
CLOSED_LOOP_KEYS = {"modes", "seconds", "scenes", "select"}
CELL_KEYS = {
    "name", "label", "train", "from", "inference", "predict_seed", "agent", "privileged",
    "latency", "x",
}  # fmt: skip
ABLATIONS_DIR = "ablations"
SPLITS = ("train", "val", "test")  # drift/experiments/runs.py Splits


@dataclass(frozen=True)
class ClosedLoopSpec:
    """Grid key ``closed_loop``: drive every cell's planner in SUMO on the grid's split
    (drift/closed_loop/, drift-sim) besides scoring it open loop (issue 18)."""

    modes: tuple[str, ...] = ("reactive",)  # reactive | log-replay
    seconds: float = 15.0  # episode length
    scenes: int = 0  # N scenes of the split (0: all), chosen by ``select``
    select: str = "first"  # first N, or N spread evenly over the split (run.SELECTIONS)


@dataclass(frozen=True)
class Cell:
    name: str
    label: str
    train: tuple[str, ...] = ()
    inference: tuple[str, ...] = ()
    predict_seed: int = 0
    agent: str | None = None
    privileged: bool = False
    latency: bool = False
    x: Any = None


@dataclass(frozen=True)
class Grid:
    name: str
    title: str
    kind: str
    reference: str | None
    split: str
    cells: tuple[Cell, ...]
    path: Path
    paper_table: str = ""
    x_label: str = ""
    proposals: bool = False  # issue 16: score every proposal, diversity, where the plan lies
    closed_loop: ClosedLoopSpec | None = None  # issue 18: closed-loop episodes of every cell
    raw: dict = field(default_factory=dict, compare=False)

    def cell(self, name: str) -> Cell:
        for cell in self.cells:
            if cell.name == name:
                return cell
        raise KeyError(name)


def grid_path(name_or_path: str | Path) -> Path:
    """A grid file: a path as given, else ``ablations/<name>.yaml`` here or beside the package."""
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml"):
        if not path.exists():
            raise ConfigError(f"grid file {path} does not exist")
        return path
    candidates = [
        Path.cwd() / ABLATIONS_DIR / f"{name_or_path}.yaml",
        Path(__file__).resolve().parents[2] / ABLATIONS_DIR / f"{name_or_path}.yaml",
    ]
    for candidate in candidates:
        if candidate.exists():
            return candidate
    known = sorted({p.stem for c in candidates for p in c.parent.glob("*.yaml")})
    raise ConfigError(
        f"unknown grid {name_or_path!r}; valid grids: {', '.join(known) or '(none found)'} "
        "(or pass a path to a .yaml file)"
    )


def _text(value: Any, where: str) -> str:
    """A label-like value: a string (or a number, written as text), never a list or mapping."""
    if isinstance(value, bool) or not isinstance(value, (str, int, float)):
        raise ConfigError(f"{where}: expected text, got {value!r}")
    return str(value)


def _typed(value: Any, kind: type, where: str) -> Any:
    """``value`` if it has the YAML type ``kind`` (bool is not an int: ``latency: 'no'`` and
    ``predict_seed: 1.5`` are refused, not read as True and 1)."""
    if type(value) is not kind:
        names = {bool: "true or false", int: "an integer", str: "a string"}
        raise ConfigError(f"{where}: expected {names[kind]}, got {value!r}")
    return value


def _overrides(value: Any, where: str) -> tuple[str, ...]:
    if value is None:
        return ()
    if not isinstance(value, list) or not all(isinstance(v, str) and "=" in v for v in value):
        raise ConfigError(f"{where}: expected a list of 'key=value' overrides, got {value!r}")
    return tuple(value)


def _closed_loop(value: Any, where: str) -> ClosedLoopSpec | None:
    """The ``closed_loop`` mapping ({modes, seconds, scenes, select}; ``true`` takes the
    defaults)."""
    if value is None or value is False:
        return None
    if value is True:
        return ClosedLoopSpec()
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: a mapping {{modes, seconds, scenes, select}} or true")
    unknown = sorted(set(value) - CLOSED_LOOP_KEYS)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; valid: "
                          f"{', '.join(sorted(CLOSED_LOOP_KEYS))}")  # fmt: skip
    modes = value.get("modes", ["reactive"])
    if (not isinstance(modes, list) or not modes
            or any(m not in ("reactive", "log-replay") for m in modes)):  # fmt: skip
        raise ConfigError(f"{where}.modes: a list of reactive / log-replay, got {modes!r}")
    seconds = value.get("seconds", 15.0)
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float)) or not seconds > 0:
        raise ConfigError(f"{where}.seconds: a positive episode length, got {seconds!r}")
    scenes = value.get("scenes", 0)
    if isinstance(scenes, bool) or not isinstance(scenes, int) or scenes < 0:
        raise ConfigError(f"{where}.scenes: a scene count ≥ 0 (0: all), got {scenes!r}")
    from drift.closed_loop.run import SELECTIONS

    select = value.get("select", "first")
    if select not in SELECTIONS:
        raise ConfigError(f"{where}.select: one of {', '.join(SELECTIONS)}, got {select!r}")
    return ClosedLoopSpec(tuple(dict.fromkeys(modes)), float(seconds), scenes, select)


def load_grid(name_or_path: str | Path) -> Grid:
    """Parse and check a grid file; every problem is a one-line ConfigError naming the place."""
    path = grid_path(name_or_path)
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        first = str(exc).strip().splitlines()[0]
        raise ConfigError(f"{path}: not valid YAML ({first})") from None
    except (OSError, UnicodeDecodeError) as exc:  # a directory, unreadable, not UTF-8 text
        raise ConfigError(f"{path}: cannot read the grid file ({type(exc).__name__})") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: a grid is a mapping with name, kind and cells")
    unknown = sorted(set(raw) - GRID_KEYS)
    if unknown:
        raise ConfigError(
            f"{path}: unknown key(s) {', '.join(unknown)}; valid: {', '.join(sorted(GRID_KEYS))}"
        )
    kind = raw.get("kind", "ablation")
    if kind not in KINDS:
        raise ConfigError(f"{path}: kind {kind!r}; valid: {', '.join(KINDS)}")
    entries = raw.get("cells")
    if not isinstance(entries, list) or not entries:
        raise ConfigError(f"{path}: 'cells' must be a non-empty list")
    by_name: dict[str, dict] = {}
    for i, entry in enumerate(entries):
        where = f"{path}: cells[{i}]"
        if not isinstance(entry, dict) or "name" not in entry:
            raise ConfigError(f"{where}: each cell is a mapping with at least a 'name'")
        bad = sorted(set(entry) - CELL_KEYS)
        if bad:
            raise ConfigError(
                f"{where} ({entry['name']}): unknown key(s) {', '.join(bad)}; valid: {', '.join(sorted(CELL_KEYS))}"
            )
        # <experiment>/<cell>/: a folder name, never . or .. (drift/names.py)
        name = path_name(_text(entry["name"], f"{where}.name"), f"{where}: cell name")
        for key, kind in (("predict_seed", int), ("agent", str), ("from", str),
                          ("privileged", bool), ("latency", bool)):  # fmt: skip
            if key in entry:
                _typed(entry[key], kind, f"{where} ({name}).{key}")
        if "label" in entry:
            _text(entry["label"], f"{where} ({name}).label")
        if entry.get("predict_seed", 0) < 0:
            raise ConfigError(f"{where} ({name}).predict_seed: must be >= 0")
        if name in by_name:
            raise ConfigError(f"{where}: duplicate cell name {name!r}")
        if "agent" in entry and ("train" in entry or "from" in entry):
            raise ConfigError(f"{where} ({name}): an agent cell trains nothing; drop train/from")
        if "agent" in entry and ("inference" in entry or entry.get("latency")):
            # an agent has no model: an inference override would be ignored (never checked) and
            # a latency cell times a trained model (drift/experiments/grid/ablate.py run_task)
            raise ConfigError(
                f"{where} ({name}): an agent cell has no model to set at inference or time; "
                "drop inference/latency"
            )
        by_name[name] = entry
    cells = []
    for i, entry in enumerate(entries):
        name = str(entry["name"])
        where = f"{path}: cells[{i}] ({name})"
        train = _overrides(entry.get("train"), f"{where}.train")
        if "from" in entry:
            source = by_name.get(str(entry["from"]))
            if source is None:
                raise ConfigError(f"{where}: 'from: {entry['from']}' names no cell of this grid")
            if "from" in source:
                raise ConfigError(f"{where}: 'from' must name a cell that trains (no chains)")
            train = _overrides(source.get("train"), f"{where}.from")
        cells.append(
            Cell(
                name=name,
                label=str(entry.get("label", name)),
                train=train,
                inference=_overrides(entry.get("inference"), f"{where}.inference"),
                predict_seed=int(entry.get("predict_seed", 0)),
                agent=entry.get("agent"),
                privileged=bool(entry.get("privileged", False)),
                latency=bool(entry.get("latency", False)),
                x=entry.get("x"),
            )
        )
    reference = raw.get("reference")
    if reference is not None:
        reference = _text(reference, f"{path}: reference")
    if reference is not None and reference not in by_name:
        raise ConfigError(f"{path}: reference {reference!r} names no cell of this grid")
    # <runs>/<grid>/ and <reports>/<grid>.md: a folder and file name (drift/names.py)
    grid_name = path_name(_text(raw.get("name", path.stem), f"{path}: name"), f"{path}: grid name")
    proposals = _typed(raw.get("proposals", False), bool, f"{path}: proposals")
    closed_loop = _closed_loop(raw.get("closed_loop"), f"{path}: closed_loop")
    split = raw.get("split", "test")
    if split not in SPLITS:
        raise ConfigError(f"{path}: split {split!r}; valid: {', '.join(SPLITS)}")
    return Grid(
        name=grid_name,
        title=_text(raw.get("title", path.stem), f"{path}: title"),
        kind=kind,
        reference=reference,
        split=split,
        cells=tuple(cells),
        path=path,
        paper_table=_text(raw.get("paper_table", ""), f"{path}: paper_table"),
        x_label=_text(raw.get("x_label", ""), f"{path}: x_label"),
        proposals=proposals,
        closed_loop=closed_loop,
        raw=raw,
    )
