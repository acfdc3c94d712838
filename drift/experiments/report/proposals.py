"""The proposal diagnostics tables and figures (issue 16 item 1), from the per-scene rows that
``drift/scoring/proposals.py`` writes for every cell of a grid with ``proposals: true``.

Three tables: the scores (final plan, oracle best-of-K, mean / median / random proposal, the
aggregation gap and how often the final plan beats every proposal), diversity and placement
(pairwise distance, endpoint spread, collapse, min-ADE / FDE, prior coverage, where the final
plan lies), and diversity per α group. Every mean is over seeds and scenes, every interval the
two-stage bootstrap of drift/experiments/report/stats.py (seeds, then scenes). Two figures: the
oracle against the final plan per scene, and endpoint spread against α.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from drift.experiments.report.experiment import PROPOSALS, CellRuns, Experiment, common_tokens
from drift.experiments.report.tables import Table, interval, pct, signed
from drift.scoring.evaluate import BOOTSTRAP_SAMPLES

METRIC = PROPOSALS[0]  # cell.scores key of the diagnostics rows
# per-α group columns of drift/scoring/proposals.py: "<quantity>_a<α>"
GROUP_COLUMN = re.compile(r"^(pairwise_ade|spread)_a(\d+(?:\.\d+)?)$")


def diagnosed(experiment: Experiment) -> list[CellRuns]:
    """The done cells with proposal diagnostics (planners with a proposal set)."""
    return [c for c in experiment.done_cells() if c.scores.get(METRIC)]


def _matrix(cell: CellRuns, column: str, tokens: list[str]) -> np.ndarray:
    """(seeds, scenes) values of one column over ``tokens``."""
    runs = cell.scores[METRIC]
    return np.array(
        [[runs[s][t].get(column, math.nan) for t in tokens] for s in sorted(runs)], float
    )


def _mean(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else math.nan


def _ci(values: np.ndarray) -> tuple[float, float]:
    from drift.experiments.report.stats import hierarchical_ci

    if not values.size or not np.isfinite(values).all():
        return math.nan, math.nan
    return hierarchical_ci(values)


def _metres(value: float) -> str:
    return "–" if math.isnan(value) else f"{value:.2f}"


def _proposal_count(cell: CellRuns) -> str:
    counts = {s.get("proposals", {}).get("proposals") for s in cell.summaries.values()}
    counts.discard(None)
    return ", ".join(str(c) for c in sorted(counts)) or "–"


def score_table(experiment: Experiment) -> Table:
    cells = diagnosed(experiment)
    tokens = common_tokens(cells, METRIC)
    header = ["Planner", "K", "Final PDMS", "Oracle best-of-K", "95% CI", "Mean", "Median",
              "Random", "Gap (oracle − final) [95% CI]", "Final beats all (%)", "Final EPDMS",
              "Oracle EPDMS", "EPDMS gap"]  # fmt: skip
    rows, csv_rows = [], []
    for cell in cells:
        m = {c: _matrix(cell, c, tokens) for c in (
            "final_pdms", "oracle_pdms", "mean_pdms", "median_pdms", "random_pdms",
            "final_beats_all_pdms", "final_epdms", "oracle_epdms")}  # fmt: skip
        gap = m["oracle_pdms"] - m["final_pdms"]
        gap_ci = _ci(gap)
        oracle_ci = _ci(m["oracle_pdms"])
        values = {c: _mean(v) for c, v in m.items()}
        epdms_gap = _mean(m["oracle_epdms"] - m["final_epdms"])
        rows.append([cell.label, _proposal_count(cell), pct(values["final_pdms"]),
                     pct(values["oracle_pdms"]), interval(*oracle_ci), pct(values["mean_pdms"]),
                     pct(values["median_pdms"]), pct(values["random_pdms"]),
                     f"{signed(_mean(gap))} {interval(*gap_ci, sign=True)}",
                     pct(values["final_beats_all_pdms"]), pct(values["final_epdms"]),
                     pct(values["oracle_epdms"]), signed(epdms_gap)])  # fmt: skip
        csv_rows.append({"cell": cell.name, "label": cell.label, "K": _proposal_count(cell),
                         **values, "oracle_pdms_ci_low": oracle_ci[0],
                         "oracle_pdms_ci_high": oracle_ci[1], "gap_pdms": _mean(gap),
                         "gap_pdms_ci_low": gap_ci[0], "gap_pdms_ci_high": gap_ci[1],
                         "gap_epdms": epdms_gap, "seed_count": len(cell.seeds)})  # fmt: skip
    caption = f"{experiment.grid.get('title', experiment.name)}: every proposal scored"
    notes = [f"Scores ×100 on {len(tokens)} scenes shared by every row, each of the K proposals "
             "of every scene scored as if it were the plan (PDMS NAVSIM v1.1, EPDMS v2.2, the "
             "fast scorer). Oracle best-of-K: the best proposal per scene, the ceiling of any "
             "selector; mean / median: over the K proposals of a scene; random: one proposal "
             "drawn per scene with a fixed seed; final beats all: share of scenes where the "
             "final plan scores above every proposal. Intervals: two-stage percentile bootstrap "
             f"(seeds, then scenes; {BOOTSTRAP_SAMPLES} resamples)."]  # fmt: skip
    return Table(caption, caption, header, rows, csv_rows, notes)


def diversity_table(experiment: Experiment) -> Table:
    cells = diagnosed(experiment)
    tokens = common_tokens(cells, METRIC)
    columns = (
        ("Pairwise ADE (m)", "pairwise_ade", _metres),
        ("Endpoint spread (m)", "spread", _metres),
        ("Collapsed (%)", "collapsed", pct),
        ("min-ADE (m)", "min_ade", _metres),
        ("min-FDE (m)", "min_fde", _metres),
        ("Prior coverage (%)", "prior_coverage", pct),
        ("Final in hull (%)", "final_in_hull", pct),
        ("Final to nearest (m)", "final_to_nearest", _metres),
    )
    header = ["Planner", *[h for h, _, _ in columns]]
    rows, csv_rows = [], []
    for cell in cells:
        values = {c: _mean(_matrix(cell, c, tokens)) for _, c, _ in columns}
        rows.append([cell.label, *[fmt(values[c]) for _, c, fmt in columns]])
        csv_rows.append({"cell": cell.name, "label": cell.label, **values})
    thresholds = next(
        (s["proposals"].get("thresholds") for c in cells for s in c.summaries.values()
         if s.get("proposals")), None)  # fmt: skip
    caption = f"{experiment.grid.get('title', experiment.name)}: diversity and placement"
    notes = [f"Means over {len(tokens)} scenes and the seeds. Pairwise ADE: mean distance "
             "between two proposals of a scene, averaged over the 8 waypoints; endpoint spread: "
             "mean distance of the proposals' 4 s endpoints to their centroid; collapsed: share "
             "of scenes whose spread is below the collapse threshold; min-ADE / min-FDE: the "
             "proposal nearest the expert; prior coverage: share of the scene's prior "
             "trajectories within 1 m ADE of some proposal; final in hull: share of the final "
             "plan's waypoints inside the convex hull of the proposals' waypoints at the same "
             "time; final to nearest: ADE from the final plan to its nearest proposal."]  # fmt: skip
    if thresholds:
        notes.append("Thresholds: " + ", ".join(f"{k} = {v}" for k, v in thresholds.items()))
    return Table(caption, caption, header, rows, csv_rows, notes)


def group_columns(cell: CellRuns) -> list[tuple[float, str, str]]:
    """(α, pairwise column, spread column) of the cell's α groups, α ascending."""
    runs = cell.scores[METRIC]
    first = next(iter(next(iter(runs.values())).values()), {})
    found: dict[float, dict[str, str]] = {}
    for column in first:
        match = GROUP_COLUMN.match(column)
        if match:
            found.setdefault(float(match.group(2)), {})[match.group(1)] = column
    return [(a, c.get("pairwise_ade", ""), c.get("spread", ""))
            for a, c in sorted(found.items())]  # fmt: skip


def group_table(experiment: Experiment) -> Table | None:
    cells = diagnosed(experiment)
    tokens = common_tokens(cells, METRIC)
    header = ["Planner", "α", "Pairwise ADE (m)", "Endpoint spread (m)"]
    rows, csv_rows = [], []
    for cell in cells:
        for alpha, pairwise, spread in group_columns(cell):
            p = _mean(_matrix(cell, pairwise, tokens)) if pairwise else math.nan
            e = _mean(_matrix(cell, spread, tokens)) if spread else math.nan
            rows.append([cell.label, f"{alpha:g}", _metres(p), _metres(e)])
            csv_rows.append({"cell": cell.name, "label": cell.label, "alpha": alpha,
                             "pairwise_ade": p, "spread": e})  # fmt: skip
    if not rows:
        return None
    caption = f"{experiment.grid.get('title', experiment.name)}: diversity per α group"
    notes = ["Within each group of proposals that share one drift intensity α (paper §III-D), "
             "as the previous table."]  # fmt: skip
    return Table(caption, caption, header, rows, csv_rows, notes)


def proposal_tables(experiment: Experiment) -> list[Table]:
    """The diagnostics tables, or none when no cell has diagnostics."""
    if not diagnosed(experiment):
        return []
    tables = [score_table(experiment), diversity_table(experiment)]
    groups = group_table(experiment)
    return tables + ([groups] if groups is not None else [])


def proposal_figures(experiment: Experiment, figure_dir: Path) -> list[Path]:
    """Oracle against final per scene (one panel per diagnosed cell) and spread against α."""
    from drift.experiments.report.figures import CURVE_IN, DPI, plt, save_png

    cells = diagnosed(experiment)
    if not cells:
        return []
    tokens = common_tokens(cells, METRIC)
    made = []
    columns = min(len(cells), 4)
    rows = math.ceil(len(cells) / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(3.2 * columns, 3.2 * rows), dpi=DPI,
                             squeeze=False, layout="constrained")  # fmt: skip
    for ax, cell in zip(axes.flat, cells, strict=False):
        final = np.nanmean(_matrix(cell, "final_pdms", tokens), axis=0)
        oracle = np.nanmean(_matrix(cell, "oracle_pdms", tokens), axis=0)
        ax.scatter(oracle, final, s=6, alpha=0.5, color="#1f77b4", linewidths=0)
        ax.plot([0, 1], [0, 1], color="0.5", lw=0.8, ls="--")
        ax.set(xlim=(-0.02, 1.02), ylim=(-0.02, 1.02), xlabel="oracle best-of-K PDMS",
               ylabel="final plan PDMS", title=cell.label)  # fmt: skip
        ax.title.set_fontsize(8)
    for ax in list(axes.flat)[len(cells) :]:
        ax.set_visible(False)
    fig.suptitle(f"{experiment.grid.get('title', experiment.name)}: oracle vs final, per scene",
                 fontsize=9)  # fmt: skip
    made.append(save_png(fig, figure_dir / f"{experiment.name}_oracle_final.png"))
    lines = [(cell, group_columns(cell)) for cell in cells]
    lines = [(cell, groups) for cell, groups in lines if groups]
    if lines:
        fig, ax = plt.subplots(figsize=CURVE_IN, dpi=DPI, layout="constrained")
        for cell, groups in lines:
            alphas = [a for a, _, s in groups if s]
            spread = [_mean(_matrix(cell, s, tokens)) for _, _, s in groups if s]
            ax.plot(alphas, spread, marker="o", label=cell.label)
        ax.set(xlabel="drift intensity α of the group", ylabel="endpoint spread (m)",
               title="Proposal diversity against α")  # fmt: skip
        ax.legend(fontsize=7)
        made.append(save_png(fig, figure_dir / f"{experiment.name}_diversity_alpha.png"))
    return made
