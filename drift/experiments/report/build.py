"""drift-report's library: the paper's tables and figures, rebuilt from run directories only.

Per experiment folder (``<runs>/<experiment>/grid.json`` + cells, drift/experiments/ablate.py)
it writes ``<out>/<experiment>.md``, ``.tex`` (booktabs, as the paper) and ``.csv``, and figures
under ``<out>/figures/``. Every table states the metric version, split, scene count, seeds,
epochs, profile, hardware and git SHA; every row of a scored grid gets a paired bootstrap 95%
interval of its PDMS (and EPDMS) difference to the reference row: the same scenes, resampled
together (per-scene scores are first averaged over the training seeds).
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drift.data.atomic import atomic_write_bytes
from drift.errors import DriftError
from drift.scoring.evaluate import BOOTSTRAP_SAMPLES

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


# ---- reading run directories -------------------------------------------------------------------
def read_scores(path: Path) -> dict[str, dict[str, float]]:
    """token → {column: value, "score": value} from a drift-eval CSV (average row dropped)."""
    out: dict[str, dict[str, float]] = {}
    with open(path, newline="") as handle:
        for row in csv.DictReader(handle):
            token = row["token"]
            if token.startswith("average"):
                continue
            out[token] = {
                k: float(v) if v not in ("", "nan") else math.nan
                for k, v in row.items()
                if k not in ("", "token", "valid")
            }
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
        cells.append(cell)
    return Experiment(root, root.name, record, cells)


# ---- statistics -------------------------------------------------------------------------------
def paired_bootstrap(row: np.ndarray, reference: np.ndarray) -> tuple[float, float, float]:
    """Mean difference row − reference and its percentile 95% interval: the scorer's seeded
    bootstrap of the per-scene differences, so both rows are resampled with the same scenes."""
    from drift.experiments.stats import paired_difference

    return paired_difference(np.atleast_2d(row), np.atleast_2d(reference))


def bootstrap_mean(values: np.ndarray) -> tuple[float, float]:
    from drift.scoring.evaluate import bootstrap_ci

    return bootstrap_ci(np.asarray(values, float))


def common_tokens(cells: list[CellRuns], metric: str) -> list[str]:
    sets = [set(runs) for c in cells for runs in c.scores.get(metric, {}).values()]
    if not sets:
        return []
    first = next(iter(cells[0].scores.get(metric, {}).values()), {})
    shared = set.intersection(*sets)
    return [t for t in first if t in shared]


# ---- the table model --------------------------------------------------------------------------
@dataclass
class Table:
    title: str
    caption: str
    header: list[str]
    rows: list[list[str]]
    csv_rows: list[dict[str, Any]]
    notes: list[str] = field(default_factory=list)


def pct(value: float) -> str:
    return "–" if value is None or math.isnan(value) else f"{100 * value:.1f}"


def signed(value: float) -> str:
    return "–" if math.isnan(value) else f"{100 * value:+.1f}"


def interval(low: float, high: float, sign: bool = False) -> str:
    if math.isnan(low):
        return "–"
    fmt = signed if sign else pct
    return f"[{fmt(low)}, {fmt(high)}]"


def metadata(experiment: Experiment) -> dict[str, Any]:
    """What every table states: versions, split, scenes, seeds, epochs, profile, hardware, SHA."""
    shas, devices, epochs, cpus = set(), set(), set(), set()
    scenes = set()
    for cell in experiment.done_cells():
        for seed, record in cell.records.items():
            env = record.get("environment", {})
            sha = env.get("git_sha", "unknown")
            shas.add(sha[:10] + ("-dirty" if sha.endswith("-dirty") else ""))
            devices.add(env.get("device", "unknown"))
            cpus.add(env.get("cpu_count"))
            budget = record.get("budget")
            if budget:
                epochs.add(f"{budget['stage1_epochs']}+{budget['stage2_epochs']}")
            summary = cell.summaries[seed]
            if "pdms" in summary:
                scenes.add(summary["pdms"]["scenes"])
    record = experiment.record
    return {
        "experiment": experiment.name,
        "profile": record.get("profile"),
        "split": record["grid"].get("split", "test"),
        "scenes": ", ".join(str(s) for s in sorted(scenes)) or "–",
        "seeds": ", ".join(str(s) for s in record.get("seeds", [])),
        "epochs (stage 1 + stage 2)": ", ".join(sorted(epochs)) or "–",
        "metric version": "PDMS NAVSIM v1.1; EPDMS NAVSIM v2.2 one-stage",
        "hardware": ", ".join(
            sorted(f"{d} ({c} CPUs)" for d, c in zip(devices, cpus, strict=False))
        )
        or "–",
        "git SHA": ", ".join(sorted(shas)) or "–",
        "overrides": " ".join(record.get("overrides", [])) or "none",
    }


def _missing(experiment: Experiment) -> list[str]:
    return [c.label for c in experiment.cells if not c.summaries]


def budget_text(cell: CellRuns) -> tuple[str, str]:
    """(epochs "stage 1 + stage 2", encoder epochs) of a row, "–" for agents and old runs."""
    budget = cell.budget()
    if budget is None:
        return "–", "–"
    epochs = f"{budget['stage1_epochs']} + {budget['stage2_epochs']}"
    return epochs, str(budget["encoder_epochs"]) if budget["encoder_epochs"] else "–"


def _row_stats(
    cell: CellRuns, reference: CellRuns | None, metric: str, tokens: list[str]
) -> dict[str, float]:
    """Mean over seeds and scenes, its interval, the seed SD and the paired Δ to the reference,
    seeds then scenes resampled (drift/experiments/stats.py)."""
    from drift.experiments.stats import align_seeds, hierarchical_ci, paired_difference, seed_sd

    runs = cell.seed_scores(metric, tokens)
    matrix = np.stack(list(runs.values())) if runs and tokens else np.empty((0, 0))
    low, high = hierarchical_ci(matrix) if matrix.size else (math.nan, math.nan)
    out = {"value": float(matrix.mean()) if matrix.size else math.nan, "low": low,
           "high": high, "sd": seed_sd(matrix) if matrix.size else math.nan,
           "diff": math.nan, "dlow": math.nan, "dhigh": math.nan}  # fmt: skip
    if reference is not None and cell is not reference and matrix.size:
        row, ref = align_seeds(runs, reference.seed_scores(metric, tokens),
                               cell.fixed, reference.fixed)  # fmt: skip
        out["diff"], out["dlow"], out["dhigh"] = paired_difference(row, ref)
    return out


def scored_table(experiment: Experiment, version: str) -> Table:
    """Tables I / IV (v1 columns + PDMS) and II (v2 columns + EPDMS), Δ to the reference."""
    metric = "pdms" if version == "v1" else "epdms"
    columns = V1_COLUMNS if version == "v1" else V2_COLUMNS
    name = "PDMS" if version == "v1" else "EPDMS"
    reference = experiment.reference
    cells = [c for c in experiment.done_cells() if metric in c.scores]
    tokens = common_tokens(cells, metric)
    show_other = version == "v1" and experiment.kind == "ablation"
    show_budget = version == "v1" and experiment.kind in ("ablation", "comparison")
    trained_seeds = [len(c.seeds) for c in cells if not c.fixed]
    multi_seed = bool(trained_seeds) and max(trained_seeds) > 1
    first = {"ablation": "Variant", "comparison": "Method", "robustness": "Seed"}.get(
        experiment.kind, experiment.grid.get("x_label") or "Cell"
    )
    header = [first]
    if show_budget:
        header += ["Epochs (s1 + s2)", "Encoder epochs"]
    if multi_seed:
        header.append("Seeds")
    header += [*[c for c, _ in columns], name, "95% CI"]
    if multi_seed:
        header.append("SD (seeds)")
    header.append(f"Δ {name} [95% CI]")
    if show_other:
        header += ["EPDMS", "Δ EPDMS [95% CI]"]
    other_tokens = common_tokens(cells, "epdms") if show_other else []
    rows, csv_rows = [], []
    for cell in cells:
        stats = _row_stats(cell, reference, metric, tokens)
        if cell is reference:
            delta = "reference"
        elif reference is None or math.isnan(stats["diff"]):
            delta = "–"
        else:
            delta = f"{signed(stats['diff'])} {interval(stats['dlow'], stats['dhigh'], sign=True)}"
        row = [cell.label + (" †" if cell.privileged else "")]
        epochs, encoder_epochs = budget_text(cell)
        if show_budget:
            row += [epochs, encoder_epochs]
        if multi_seed:
            row.append("–" if cell.fixed else str(len(cell.seeds)))
        row += [*[pct(cell.metric_mean(metric, col)) for _, col in columns], pct(stats["value"]),
                interval(stats["low"], stats["high"])]  # fmt: skip
        if multi_seed:
            row.append(pct(stats["sd"]))
        row.append(delta)
        entry: dict[str, Any] = {
            "cell": cell.name, "label": cell.label, "seed_count": len(cell.seeds),
            "epochs": epochs, "encoder_epochs": encoder_epochs,
            **{abbr: cell.metric_mean(metric, col) for abbr, col in columns},
            name: stats["value"], f"{name}_ci_low": stats["low"], f"{name}_ci_high": stats["high"],
            f"delta_{name}": stats["diff"], f"delta_{name}_ci_low": stats["dlow"],
            f"delta_{name}_ci_high": stats["dhigh"], f"{name}_seed_sd": stats["sd"],
        }  # fmt: skip
        if show_other:
            other = _row_stats(cell, reference, "epdms", other_tokens)
            row.append(pct(other["value"]))
            if cell is reference:
                row.append("reference")
            elif math.isnan(other["diff"]):
                row.append("–")
            else:
                row.append(f"{signed(other['diff'])} "
                           f"{interval(other['dlow'], other['dhigh'], sign=True)}")  # fmt: skip
            entry.update({"EPDMS": other["value"], "delta_EPDMS": other["diff"],
                          "delta_EPDMS_ci_low": other["dlow"],
                          "delta_EPDMS_ci_high": other["dhigh"],
                          "EPDMS_seed_sd": other["sd"]})  # fmt: skip
        rows.append(row)
        csv_rows.append(entry)
    if multi_seed:
        notes = [f"Scores ×100 on {len(tokens)} scenes shared by every row, averaged over each "
                 "row's training seeds; SD: standard deviation over seeds of each seed's mean. "
                 "Intervals: two-stage percentile bootstrap, the seeds resampled, then the "
                 f"scenes ({BOOTSTRAP_SAMPLES} resamples); Δ is the paired difference to the "
                 "reference row (the same seeds and the same scenes resampled for both)."]  # fmt: skip
    else:
        notes = [f"Scores ×100 on {len(tokens)} scenes shared by every row; Δ is the paired "
                 "difference to the reference row with a 95% paired bootstrap interval "
                 f"({BOOTSTRAP_SAMPLES} resamples of the scenes)."]  # fmt: skip
    if show_budget:
        notes.append("Epochs (s1 + s2): the training epochs of stage 1 (drift loss, decoder) and "
                     "stage 2 (all losses); encoder epochs: those in which the encoder backbone "
                     "trains (train.stage1_encoder); the Aggregation Head trains in stage 2 "
                     "only. A row with an inference change reuses its model's training.")  # fmt: skip
    if any(c.privileged for c in cells):
        notes.append("† privileged reference: sees the logged future (human) or the map, route "
                     "and agents (PDM-Closed); not a planner from sensors.")  # fmt: skip
    missing = _missing(experiment)
    if missing:
        notes.append(f"Not done yet (no summary.json): {', '.join(missing)}.")
    title = experiment.grid.get("title", experiment.name)
    paper = experiment.grid.get("paper_table", "")
    if experiment.kind == "comparison":
        paper = "I" if version == "v1" else "II"
    caption = f"{title} ({name}, NAVSIM {'v1.1' if version == 'v1' else 'v2.2 one-stage'})"
    if paper:
        caption += f"; paper Table {paper}"
    return Table(caption, caption, header, rows, csv_rows, notes)


def robustness_table(experiment: Experiment) -> Table:
    """Table III: best, worst and mean over the inference noise seeds, per metric."""
    cells = [c for c in experiment.done_cells() if "pdms" in c.scores]
    header = ["Metric", "Seed", "Score"]
    rows, csv_rows = [], []
    for metric, name in (("pdms", "PDMS"), ("epdms", "EPDMS")):
        values = [(c.label, c.metric_mean(metric)) for c in cells]
        if not values:
            continue
        best = max(values, key=lambda v: v[1])
        worst = min(values, key=lambda v: v[1])
        mean = float(np.mean([v for _, v in values]))
        deviation = max(abs(v - mean) for _, v in values)
        rows += [[name, f"{best[0]} (best)", f"{100 * best[1]:.2f}"],
                 [name, f"{worst[0]} (worst)", f"{100 * worst[1]:.2f}"],
                 [name, f"avg. of {len(values)} seeds", f"{100 * mean:.2f}"],
                 [name, "max. abs. deviation from the mean", f"{100 * deviation:.2f}"]]  # fmt: skip
        csv_rows += [{"metric": name, "seed": label, "score": v} for label, v in values]
    caption = f"{experiment.grid.get('title', experiment.name)}; paper Table III"
    notes = ["Scores ×100. One trained model; only the proposal noise seed changes."]
    missing = _missing(experiment)
    if missing:
        notes.append(f"Not done yet: seeds {', '.join(missing)}.")
    return Table(caption, caption, header, rows, csv_rows, notes)


def latency_table(experiment: Experiment) -> Table:
    header = ["Model", "K", "Module median (ms)", "Module p90", "Full median (ms)", "Full p90",
              "Device", "Threads"]  # fmt: skip
    rows, csv_rows = [], []
    for cell in experiment.done_cells():
        for seed in cell.seeds:
            lat = cell.summaries[seed].get("latency")
            if not lat:
                continue
            rows.append([cell.label, str(lat["proposals"]),
                         f"{lat['module']['median_ms']:.2f}", f"{lat['module']['p90_ms']:.2f}",
                         f"{lat['full']['median_ms']:.2f}", f"{lat['full']['p90_ms']:.2f}",
                         lat["device"], str(lat["threads"])])  # fmt: skip
            csv_rows.append({"cell": cell.name, "seed": seed, "proposals": lat["proposals"],
                             "module_median_ms": lat["module"]["median_ms"],
                             "module_p90_ms": lat["module"]["p90_ms"],
                             "full_median_ms": lat["full"]["median_ms"],
                             "full_p90_ms": lat["full"]["p90_ms"], "device": lat["device"],
                             "threads": lat["threads"], "protocol": lat["protocol"]})  # fmt: skip
    caption = experiment.grid.get("title", "Latency") + " (batch 1)"
    notes = ["Module: proposal generator + aggregator from precomputed scene tokens; full: "
             "encoder included. Protocol simple-timer-v1 (drift/experiments/latency.py)."]  # fmt: skip
    return Table(caption, caption, header, rows, csv_rows, notes)


# ---- writers ----------------------------------------------------------------------------------
def _meta_lines(meta: dict[str, Any]) -> list[str]:
    return [f"{k}: {v}" for k, v in meta.items()]


RUNS_SOURCE = "from the run directories"


def markdown(
    tables: list[Table], meta: dict[str, Any], figures: list[Path], out: Path,
    source: str = RUNS_SOURCE,
) -> str:  # fmt: skip
    lines = [f"# {meta['experiment']}", "", f"Generated by `drift-report` {source}; "
             "do not edit by hand.", ""]  # fmt: skip
    lines += [f"- {line}" for line in _meta_lines(meta)]
    for table in tables:
        lines += ["", f"## {table.title}", ""]
        lines.append("| " + " | ".join(table.header) + " |")
        lines.append("|" + "|".join("---" for _ in table.header) + "|")
        lines += ["| " + " | ".join(row) + " |" for row in table.rows]
        lines += [""] + [f"{note}" for note in table.notes]
    for figure in figures:
        lines += ["", f"![{figure.stem}]({figure.relative_to(out).as_posix()})"]
    return "\n".join(lines) + "\n"


def _tex_escape(text: str) -> str:
    for a, b in (("\\", r"\textbackslash{}"), ("&", r"\&"), ("%", r"\%"), ("_", r"\_"),
                 ("#", r"\#"), ("†", r"$^\dagger$"), ("Δ", r"$\Delta$"), ("α", r"$\alpha$"),
                 ("–", "--"), ("|", r"$|$"), ("×", r"$\times$")):  # fmt: skip
        text = text.replace(a, b)
    return text


def latex(tables: list[Table], meta: dict[str, Any]) -> str:
    out = ["% Generated by drift-report from the run directories; do not edit by hand.",
           "% needs \\usepackage{booktabs}"]  # fmt: skip
    for table in tables:
        meta_text = "; ".join(_meta_lines(meta))
        out += ["\\begin{table}[t]", "  \\centering",
                f"  \\caption{{{_tex_escape(table.caption)}. {_tex_escape(meta_text)}.}}",
                "  \\begin{tabular}{l" + "c" * (len(table.header) - 1) + "}", "    \\toprule",
                "    " + " & ".join(f"\\textbf{{{_tex_escape(h)}}}" for h in table.header) + " \\\\",
                "    \\midrule"]  # fmt: skip
        out += ["    " + " & ".join(_tex_escape(c) for c in row) + " \\\\" for row in table.rows]
        out += ["    \\bottomrule", "  \\end{tabular}", "\\end{table}", ""]
    return "\n".join(out)


def csv_text(tables: list[Table], meta: dict[str, Any]) -> str:
    buffer = io.StringIO()
    for table in tables:
        columns: list[str] = ["table"]
        for row in table.csv_rows:
            columns += [k for k in row if k not in columns]
        clash = sorted(set(columns) & set(meta))
        if clash:  # a row value must never be overwritten by the table's metadata
            raise ValueError(f"table {table.title!r}: columns {clash} are also metadata keys")
        columns += list(meta)
        writer = csv.DictWriter(buffer, fieldnames=columns, lineterminator="\n")
        writer.writeheader()
        for row in table.csv_rows:
            writer.writerow({"table": table.title, **row, **meta})
        buffer.write("\n")
    return buffer.getvalue()


def _figures(experiment: Experiment, out: Path) -> list[Path]:
    """Fig. 3 style proposals of the reference cell; PDMS curves for sweeps."""
    from drift.experiments import figures

    made: list[Path] = []
    figure_dir = out / "figures"
    reference = experiment.reference
    if experiment.kind in ("ablation", "comparison") and reference is not None:
        seed = reference.seeds[0]
        record = reference.records.get(seed, {})
        split = experiment.record["grid"].get("split", "test")
        predictions = (
            experiment.root / reference.name / f"seed_{seed}" / "predictions" / f"{split}.npz"
        )
        scenes = record.get("scenes", {}).get(split)
        if scenes and Path(scenes).exists() and predictions.exists():
            tokens = figures.pick_scenes(scenes, predictions, n=4, seed=0)
            path = figure_dir / f"{experiment.name}_proposals.png"
            figures.proposals_figure(scenes, predictions, tokens, path,
                                     title=f"{reference.label}: proposals by α, plan, expert")  # fmt: skip
            made.append(path)
        train = record.get("scenes", {}).get("train")
        from drift.data.prior import prior_path  # the derived-data cache, not the train cache

        if train and (Path(train) / "manifest.json").exists() and prior_path(train).exists():
            path = figure_dir / f"{experiment.name}_prior.png"
            made.append(Path(prior_figure(train, path)))
    if experiment.kind == "sweep":
        cells = [c for c in experiment.done_cells() if "pdms" in c.scores]
        tokens = common_tokens(cells, "pdms")
        rows = []
        for cell in cells:
            scores = cell.per_scene("pdms", tokens)
            low, high = bootstrap_mean(scores)
            rows.append({"x": cell.x if cell.x is not None else cell.label,
                         "pdms": float(scores.mean()), "ci_low": low, "ci_high": high})  # fmt: skip
        if rows:
            categorical = not all(isinstance(r["x"], (int, float)) for r in rows)
            path = figure_dir / f"{experiment.name}_pdms.png"
            figures.curve_figure(rows, "x", path, experiment.grid.get("x_label", "cell"),
                                 experiment.grid.get("title", experiment.name), categorical)  # fmt: skip
            made.append(path)
    return made


def prior_figure(train_dir: str | Path, out: Path, scan: int = 500) -> str:
    """Fig. 2: the unconditional prior set of the first train scene (of the first ``scan``)
    whose set is full and whose expert turns the most: a set that shows the map's options."""
    from itertools import islice

    from drift.data.cache import SceneCache
    from drift.data.prior import draw_prior, load_prior

    cache, prior = SceneCache(train_dir), load_prior(train_dir)
    best, best_turn = cache.tokens[0], -1.0
    for scene in islice(iter(cache), scan):
        sets, count = prior.get(scene.token)
        turn = abs(float(scene.human_trajectory()[-1, 2]))
        if int(count) >= len(sets) and turn > best_turn:
            best, best_turn = scene.token, turn
    return draw_prior(train_dir, best, out)


def build_report(experiment_dir: str | Path, out: str | Path, figures: bool = True) -> list[Path]:
    """Write <out>/data/<experiment>.json.xz (the per-scene scores, drift/experiments/
    report_data.py), then <out>/<experiment>.{md,tex,csv} from it (+ figures); returns the
    written paths."""
    from drift.experiments.report_data import (
        SUFFIX,
        experiment_data,
        load_experiment_data,
        write_experiment_data,
    )

    experiment = load_experiment(experiment_dir)
    out = Path(out)
    made = _figures(experiment, out) if figures else []
    data = experiment_data(experiment, [p.relative_to(out).as_posix() for p in made])
    data_path = write_experiment_data(data, out / "data" / f"{experiment.name}{SUFFIX}")
    rebuilt, _ = load_experiment_data(data, experiment.root)
    return [data_path, *write_tables(rebuilt, out, made), *made]


def build_report_from_data(data_path: str | Path, out: str | Path) -> list[Path]:
    """<out>/<experiment>.{md,tex,csv} from a report data file alone (no runs, no figures: the
    figures it names are linked as they were made)."""
    from drift.experiments.report_data import load_experiment_data, read_experiment_data

    data_path = Path(data_path)
    experiment, figures = load_experiment_data(read_experiment_data(data_path), data_path)
    out = Path(out)
    return write_tables(experiment, out, [out / f for f in figures])


def data_source(name: str) -> str:
    from drift.experiments.report_data import SUFFIX

    return (f"from the per-scene scores in `data/{name}{SUFFIX}` (made from the run "
            "directories; `drift-report --from-data` rebuilds this file from it)")  # fmt: skip


def write_tables(experiment: Experiment, out: Path, made: list[Path]) -> list[Path]:
    meta = metadata(experiment)
    if experiment.kind == "robustness":
        tables = [robustness_table(experiment)]
    elif experiment.kind == "latency":
        tables = [latency_table(experiment)]
    elif experiment.kind == "comparison":
        tables = [scored_table(experiment, "v1"), scored_table(experiment, "v2")]
    else:
        tables = [scored_table(experiment, "v1")]
        if experiment.kind == "ablation":
            tables.append(scored_table(experiment, "v2"))
    written = []
    for suffix, text in (
        (".md", markdown(tables, meta, made, out, data_source(experiment.name))),
        (".tex", latex(tables, meta)),
        (".csv", csv_text(tables, meta)),
    ):
        path = out / f"{experiment.name}{suffix}"
        atomic_write_bytes(path, text.encode())
        written.append(path)
    return written


def find_experiments(runs: str | Path) -> list[Path]:
    return sorted(p.parent for p in Path(runs).glob("*/grid.json"))


def log_wandb(paths: list[Path], project: str = "drift", mode: str = "offline") -> None:
    """The same tables as wandb Tables (offline by default, ecosystem.md)."""
    try:
        import wandb
    except ImportError:
        raise DriftError("--wandb needs wandb: pip install -e '.[wandb]'") from None
    run = wandb.init(project=project, mode=mode, job_type="report")
    for path in paths:
        if path.suffix == ".csv":
            with open(path, newline="") as handle:
                rows = [r for r in csv.reader(handle) if r]
            if rows:
                run.log({path.stem: wandb.Table(columns=rows[0], data=rows[1:])})
    run.finish()


def sweep_table(runs: str | Path) -> tuple[Table, dict[str, Any]] | None:
    """The best trial of every study under <runs>/sweeps (drift-sweep): its params, its val
    objective and its test scores (re-scored once, never the objective)."""
    paths = sorted(Path(runs).glob("sweeps/*/best/summary.json"))
    if not paths:
        return None
    header = ["Study", "Kind", "Trials", "Best params", "Val objective", "Test PDMS [95% CI]",
              "Test EPDMS"]  # fmt: skip
    rows, csv_rows, shas, profiles = [], [], set(), set()
    for path in paths:
        best = json.loads(path.read_text())
        test = best["test"]
        pdms, epdms = test["pdms"], test["epdms"]
        params = ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                           for k, v in best["params"].items())  # fmt: skip
        trials = sum(best.get("trials", {}).values())
        rows.append([best["study"], best["kind"], str(trials), params,
                     f"{best['metric'].upper()} {pct(best['val']['score'])}",
                     f"{pct(pdms['score'])} {interval(*pdms['score_ci95'])}",
                     pct(epdms["score"])])  # fmt: skip
        csv_rows.append({"study": best["study"], "kind": best["kind"], "trials": trials,
                         **{f"param_{k}": v for k, v in best["params"].items()},
                         "val_metric": best["metric"], "val_score": best["val"]["score"],
                         "test_pdms": pdms["score"], "test_pdms_ci_low": pdms["score_ci95"][0],
                         "test_pdms_ci_high": pdms["score_ci95"][1],
                         "test_epdms": epdms["score"], "test_scenes": pdms["scenes"]})  # fmt: skip
        shas.add(str(best.get("git_sha", "unknown"))[:10])
        profiles.add(str(best.get("profile")))
    caption = "Sweeps: the best trial by val, re-scored on test"
    notes = ["Scores ×100. The objective is the val split; test is scored once, for the best "
             "trial only (drift-sweep best)."]  # fmt: skip
    meta = {"experiment": "sweeps", "profile": ", ".join(sorted(profiles)),
            "git SHA": ", ".join(sorted(shas))}  # fmt: skip
    return Table(caption, caption, header, rows, csv_rows, notes), meta


def build_sweep_report(runs: str | Path, out: str | Path) -> list[Path]:
    """<out>/sweeps.{md,tex,csv} when <runs>/sweeps holds finished studies."""
    found = sweep_table(runs)
    if found is None:
        return []
    table, meta = found
    out = Path(out)
    written = []
    for suffix, text in ((".md", markdown([table], meta, [], out)), (".tex", latex([table], meta)),
                         (".csv", csv_text([table], meta))):  # fmt: skip
        path = out / f"sweeps{suffix}"
        atomic_write_bytes(path, text.encode())
        written.append(path)
    return written


# ---- drift-bench JSON files (drift-report --bench) -------------------------------------------
BENCH_LATENCY = "drift-latency"  # protocol prefix of drift-bench latency files
BENCH_THROUGHPUT = "drift-train-throughput"  # and of drift-bench train-throughput files
PAPER_LATENCY = ("paper (RTX 4090, protocol unstated): module 10.82 ms for 48 proposals, full "
                 "model 66.43 ms")  # fmt: skip


def load_bench(path: str | Path) -> dict[str, Any]:
    """A drift-bench latency or train-throughput JSON file, or a one-line DriftError."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise DriftError(f"{path}: no such bench file") from None
    except (OSError, ValueError) as exc:
        raise DriftError(f"{path}: not a readable JSON file ({type(exc).__name__})") from None
    protocol = str(data.get("protocol", "")) if isinstance(data, dict) else ""
    if not protocol.startswith((BENCH_LATENCY, BENCH_THROUGHPUT)):
        raise DriftError(
            f"{path}: not a drift-bench latency or train-throughput file (protocol "
            f"{protocol or 'missing'}); write one with drift-bench latency --out FILE.json"
        )
    if protocol.startswith(BENCH_LATENCY) and not isinstance(data.get("results"), list):
        raise DriftError(f"{path}: latency file without results")
    data["_source"] = str(path)
    return data


def find_bench(runs: str | Path) -> list[Path]:
    """The bench files drift-report picks up by itself: <runs>/bench/*.json."""
    return sorted(Path(runs).glob("bench/*.json"))


def _ms(value: Any) -> str:
    return "–" if value is None else f"{value:.3f}"


def _metres(value: Any) -> str:
    return "–" if value is None else f"{value:.1e}"


def _device_label(data: dict[str, Any]) -> str:
    hw = data["hardware"]
    return (
        f"{hw['device']}, {hw['threads']} thread(s)"
        if hw["device_type"] == "cpu"
        else (hw["device"])
    )


def bench_latency_tables(data: dict[str, Any]) -> list[Table]:
    """The latency table (every generator × part × compile mode × precision) and the K sweep
    of one drift-bench latency file."""
    device = _device_label(data)
    ratio = {(r["part"], r["compile"], r["precision"]): r["diffusion_over_drift"]
             for r in data.get("ratios", []) if r["table"] == "results"}  # fmt: skip
    header = ["Generator", "Part", "K", "Compile", "Precision", "Median (ms)", "p90 (ms)",
              "IQR (ms)", "Calls", "Compile (s)", "Plan Δ (m)", "Proposals Δ (m)",
              "Diffusion / DRIFT"]  # fmt: skip
    rows, csv_rows, problems = [], [], []
    for r in data["results"]:
        ok = r["status"] == "ok"
        key = (r["part"], r["compile"], r["precision"])
        compile_s = r.get("first_call_s")
        is_reference = (r["compile"], r["precision"]) == ("eager", "fp32")
        rows.append([
            r["generator"], r["part"], str(r["proposals"]), r["compile"], r["precision"],
            _ms(r.get("median_ms")) if ok else r["status"], _ms(r.get("p90_ms")),
            _ms(r.get("iqr_ms")), str(r.get("calls", "–")),
            "–" if compile_s is None else f"{compile_s:.1f}",
            "reference" if is_reference and ok else _metres(r.get("plan_max_diff_m")),
            "reference" if is_reference and ok else _metres(r.get("proposals_max_diff_m")),
            f"×{ratio[key]:.2f}" if r["generator"] == "diffusion" and key in ratio else "",
        ])  # fmt: skip
        if not ok:
            problems.append(f"{r['generator']} {r['part']} {r['compile']}/{r['precision']}: "
                            f"{r['status']} ({r.get('reason')})")  # fmt: skip
        csv_rows.append({
            "generator": r["generator"], "part": r["part"], "proposals": r["proposals"],
            "compile": r["compile"], "precision": r["precision"], "status": r["status"],
            "median_ms": r.get("median_ms"), "p90_ms": r.get("p90_ms"),
            "iqr_ms": r.get("iqr_ms"), "calls": r.get("calls"), "warmup": r.get("warmup"),
            "compile_first_call_s": compile_s, "plan_max_diff_m": r.get("plan_max_diff_m"),
            "proposals_max_diff_m": r.get("proposals_max_diff_m"),
            "diffusion_over_drift": ratio.get(key) if r["generator"] == "diffusion" else None,
            "reason": r.get("reason"), "file": Path(data["_source"]).name,
        })  # fmt: skip
    caption = f"Latency at batch 1 ({data['profile']} profile, {device})"
    notes = [
        "Module: condition tokens + proposal generator + Aggregation Head (α pooling included) "
        "from precomputed scene tokens; full: encoder included, from preprocessed frames. "
        f"Median, p90 and IQR of {data['calls']} per-call samples after {data['warmup']} warm-up "
        "calls (torch.utils.benchmark.Timer); compile (s): the first call of a compiled "
        "callable, not in the timings (a `default` full row after the first reuses the "
        "compiled encoder, so its first call is short). Δ: the largest waypoint distance of "
        "the final plan and of the proposals to fp32 eager on the same noise.",
        f"{data['weights']}.",
        f"For comparison, the {PAPER_LATENCY}.",
    ]
    cache = data.get("inductor_cache") or {}
    if cache.get("warm_at_start"):
        notes.append(f"The compile cache ({cache['dir']}) was warm at the start: compile times "
                     "are those of a cached compile, not a cold one.")  # fmt: skip
    if data.get("quick"):
        notes.insert(0, "QUICK RUN (--quick): fewer calls than the protocol; not for reporting.")
    if not data.get("complete", True):
        notes.insert(0, "INCOMPLETE: the benchmark stopped before its end; rows are missing.")
    notes += [f"Not measured: {p}." for p in problems]
    tables = [Table(caption, caption, header, rows, csv_rows, notes)]
    sweep = [r for r in data.get("k_sweep", [])]
    if sweep:
        names = list(dict.fromkeys(r["generator"] for r in sweep))
        index = {(r["generator"], r["proposals"]): r for r in sweep}
        ks = data.get("k_sweep_values") or sorted({r["proposals"] for r in sweep})
        header = ["K"] + [f"{n} {c}" for n in names for c in ("median (ms)", "p90 (ms)")]
        if {"drift", "diffusion"} <= set(names):
            header.append("Diffusion / DRIFT")
        rows, csv_rows = [], []
        for k in ks:
            row = [str(k)]
            entry: dict[str, Any] = {"proposals": k}
            for n in names:
                r = index.get((n, k))
                ok = r is not None and r["status"] == "ok"
                row += [_ms(r["median_ms"]) if ok else (r["status"] if r else "–"),
                        _ms(r["p90_ms"]) if ok else "–"]  # fmt: skip
                entry[f"{n}_median_ms"] = r.get("median_ms") if r else None
                entry[f"{n}_p90_ms"] = r.get("p90_ms") if r else None
                entry[f"{n}_weights"] = r.get("weights") if r else None
            if "Diffusion / DRIFT" in header:
                a, b = index.get(("drift", k)), index.get(("diffusion", k))
                value = (b["median_ms"] / a["median_ms"] if a and b and a["status"] == "ok"
                         and b["status"] == "ok" else None)  # fmt: skip
                row.append("–" if value is None else f"×{value:.2f}")
                entry["diffusion_over_drift"] = value
            rows.append(row)
            csv_rows.append(entry)
        caption = f"Module latency against the proposal count K ({data['profile']}, {device})"
        notes = ["Eager fp32, batch 1; the configured α mix with its counts scaled to K. "
                 "Diffusion has one proposal per anchor: at a K other than its anchor count it "
                 "is a random-init generator with K anchors (the weights columns of the CSV)."]  # fmt: skip
        tables.append(Table(caption, caption, header, rows, csv_rows, notes))
    return tables


def bench_throughput_table(data: dict[str, Any]) -> Table:
    header = ["Stage", "Precision", "Batch", "Steps/s", "Samples/s", "Step median (ms)",
              "Step p90 (ms)", "Steps", "Peak memory (GiB)"]  # fmt: skip
    row = [str(data["stage"]), data["precision"], str(data["batch_size"]),
           f"{data['steps_per_s']:.2f}", f"{data['samples_per_s']:.1f}",
           f"{1e3 * data['step_median_s']:.1f}", f"{1e3 * data['step_p90_s']:.1f}",
           str(data["steps"]), str(data.get("peak_memory_gib", "–"))]  # fmt: skip
    entry = {k: data.get(k) for k in ("stage", "precision", "batch_size", "steps_per_s",
                                      "samples_per_s", "step_median_s", "step_p90_s", "steps",
                                      "warmup_steps", "peak_memory_gib")}  # fmt: skip
    entry["file"] = Path(data["_source"]).name
    caption = f"Training throughput ({data['profile']} profile, {_device_label(data)})"
    notes = ["Optimizer steps on one synthetic batch already on the device (data loading not "
             "timed): training_step, backward, clipping, AdamW, scheduler. "
             f"{data['weights']}."]  # fmt: skip
    if data.get("attempts"):
        sizes = ", ".join(str(a["batch_size"]) for a in data["attempts"])
        notes.append(f"Out of memory at batch size {sizes}; halved.")
    if data.get("quick"):
        notes.insert(0, "QUICK RUN (--quick): 2 steps; not for reporting.")
    return Table(caption, caption, header, [row], [entry], notes)


def bench_metadata(files: list[dict[str, Any]], name: str) -> dict[str, Any]:
    def joined(values: Any) -> str:
        return ", ".join(sorted({str(v) for v in values})) or "–"

    shas = []
    for d in files:
        sha = str(d["hardware"]["git_sha"])
        shas.append(sha[:10] + ("-dirty" if sha.endswith("-dirty") else ""))
    return {
        "experiment": name,
        "profile": joined(d["profile"] for d in files),
        "protocol": joined(d["protocol"] for d in files),
        "device": joined(d["hardware"]["device"] for d in files),
        "CPU": joined(d["hardware"]["cpu_model"] for d in files),
        "threads": joined(d["hardware"]["threads"] for d in files),
        "torch / CUDA": joined(
            f"{d['hardware']['torch']} / {d['hardware']['cuda'] or '–'}" for d in files
        ),  # fmt: skip
        "git SHA": joined(shas),
        "seed": joined(d.get("seed") for d in files),
        "config hash": joined(d.get("config_hash") for d in files),
        "created": joined(d.get("created") for d in files),
        "files": ", ".join(Path(d["_source"]).name for d in files),
    }


def build_bench_report(paths: list[str | Path], out: str | Path) -> list[Path]:
    """<out>/latency_bench-<profile>.{md,tex,csv} per profile from drift-bench JSON files
    (latency and train-throughput; several files of one profile go into one report)."""
    by_profile: dict[str, list[dict[str, Any]]] = {}
    for path in paths:
        data = load_bench(path)
        by_profile.setdefault(str(data["profile"]), []).append(data)
    out = Path(out)
    written = []
    for profile, files in sorted(by_profile.items()):
        name = f"latency_bench-{profile}"
        tables: list[Table] = []
        for data in files:
            if str(data["protocol"]).startswith(BENCH_LATENCY):
                tables += bench_latency_tables(data)
            else:
                tables.append(bench_throughput_table(data))
        meta = bench_metadata(files, name)
        for suffix, text in ((".md", markdown(tables, meta, [], out)), (".tex", latex(tables, meta)),
                             (".csv", csv_text(tables, meta))):  # fmt: skip
            path = out / f"{name}{suffix}"
            atomic_write_bytes(path, text.encode())
            written.append(path)
    return written
