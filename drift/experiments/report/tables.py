"""The paper's tables as data: scored (Tables I, II, IV), robustness (III) and latency rows, each
scored row with a paired bootstrap 95% interval of its difference to the reference row (the same
scenes resampled together; per-scene scores first averaged over the training seeds)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drift.experiments.report.experiment import (
    V1_COLUMNS,
    V2_COLUMNS,
    CellRuns,
    Experiment,
    common_tokens,
)
from drift.scoring.evaluate import BOOTSTRAP_SAMPLES


# ---- statistics -------------------------------------------------------------------------------
def paired_bootstrap(row: np.ndarray, reference: np.ndarray) -> tuple[float, float, float]:
    """Mean difference row − reference and its percentile 95% interval: the scorer's seeded
    bootstrap of the per-scene differences, so both rows are resampled with the same scenes."""
    from drift.experiments.report.stats import paired_difference

    return paired_difference(np.atleast_2d(row), np.atleast_2d(reference))


def bootstrap_mean(values: np.ndarray) -> tuple[float, float]:
    from drift.scoring.evaluate import bootstrap_ci

    return bootstrap_ci(np.asarray(values, float))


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
    seeds then scenes resampled (drift/experiments/report/stats.py)."""
    from drift.experiments.report.stats import (
        align_seeds,
        hierarchical_ci,
        paired_difference,
        seed_sd,
    )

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


LATENCY_PROTOCOL = "drift-latency-v2"  # = drift.experiments.bench.protocol.PROTOCOL (no torch here)
# where each latency protocol a run may have recorded is written down: simple-timer-v1 was the
# grids' own timer before issue 14 (its path as those reports print it, so committed reports are
# re-derived byte for byte, tests/test_reports_rederive.py); grids now time with drift-latency-v2
PROTOCOL_MODULES = {
    "simple-timer-v1": "drift/experiments/latency.py",
    "drift-latency-v2": "drift/experiments/bench/protocol.py",
}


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
    protocols = sorted({row["protocol"] for row in csv_rows}) or [LATENCY_PROTOCOL]
    where = ", ".join(f"{p} ({PROTOCOL_MODULES.get(p, PROTOCOL_MODULES[LATENCY_PROTOCOL])})"
                      for p in protocols)  # fmt: skip
    notes = ["Module: proposal generator + aggregator from precomputed scene tokens; full: "
             f"encoder included. Protocol {where}."]  # fmt: skip
    return Table(caption, caption, header, rows, csv_rows, notes)
