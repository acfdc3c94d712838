"""Open loop against closed loop (issue 18 item 3), from the cells of a grid with ``closed_loop``.

NAVSIM's claim is that its open-loop PDM score tracks closed-loop driving. For every planner of
the grid this puts its open-loop PDMS (v1) beside its closed-loop score (drift/closed_loop/
metrics.py, modelled on nuPlan's CLS) on the same scenes, and measures the agreement:
- across planners: Spearman's ρ and Kendall's τ between the planners' mean PDMS and mean
  closed-loop score (SciPy), with a 95 % interval from resampling the scenes (each resample
  recomputes every planner's means, then the rank correlation);
- per scene: Spearman's ρ between a scene's PDMS and its closed-loop score, over every planner
  and scene, with the same scene bootstrap.

Means are over training seeds and scenes; intervals of a mean are the two-stage bootstrap of
drift/experiments/report/stats.py. The scenes are those every cell has both scores for (the
``closed_loop.scenes`` the grid drove, chosen by ``closed_loop.select``).
"""

from __future__ import annotations

import math

import numpy as np

from drift.experiments.report.experiment import (
    CLOSED_LOOP_MODES,
    CellRuns,
    Experiment,
    closed_loop_metric,
    common_tokens,
)
from drift.experiments.report.stats import hierarchical_ci
from drift.experiments.report.tables import Table, interval, pct
from drift.scoring.evaluate import BOOTSTRAP_SEED

CORRELATION_SAMPLES = 2000  # scene resamples of a rank correlation (each recomputes every mean)


def driven(experiment: Experiment) -> list[CellRuns]:
    """The done cells with closed-loop episodes in some mode."""
    return [c for c in experiment.done_cells()
            if any(c.scores.get(closed_loop_metric(m)) for m in CLOSED_LOOP_MODES)]  # fmt: skip


def _modes(cells: list[CellRuns]) -> list[str]:
    return [m for m in CLOSED_LOOP_MODES if all(c.scores.get(closed_loop_metric(m)) for c in cells)]


def _matrix(cell: CellRuns, metric: str, column: str, tokens: list[str]) -> np.ndarray:
    """(seeds, scenes) of one column; a seed without the metric is left out."""
    runs = cell.scores.get(metric, {})
    return np.array([[runs[s][t].get(column, math.nan) for t in tokens] for s in sorted(runs)],
                    float).reshape(len(runs), len(tokens))  # fmt: skip


def _tokens(cells: list[CellRuns], modes: list[str]) -> list[str]:
    """The scenes every cell has an open-loop score and a scored episode of every mode for (an
    episode whose SUMO process crashed has no score: that scene leaves every row, paired)."""
    shared = set(common_tokens(cells, "pdms"))
    for mode in modes:
        metric = closed_loop_metric(mode)
        shared &= set(common_tokens(cells, metric))
        for cell in cells:
            for rows in cell.scores.get(metric, {}).values():
                shared -= {t for t, row in rows.items() if math.isnan(row.get("score", math.nan))}
    return [t for t in common_tokens(cells, "pdms") if t in shared]


def _rate(values: np.ndarray) -> np.ndarray:
    """1 where a first-infraction time was recorded (a number), 0 where none (NaN)."""
    return (~np.isnan(values)).astype(float)


def comparison_table(experiment: Experiment) -> Table | None:
    cells = driven(experiment)
    modes = _modes(cells)
    tokens = _tokens(cells, modes)
    if not cells or not modes or not tokens:
        return None
    header = ["Planner", "PDMS", "95% CI"]
    for mode in modes:
        header += [f"CL score ({mode})", "95% CI", "infractions %", "collisions %",
                   "off road %", "progress / human %"]  # fmt: skip
    rows, csv_rows = [], []
    for cell in cells:
        pdms = _matrix(cell, "pdms", "score", tokens)
        label = cell.label + (" †" if cell.privileged else "")
        row = [label, pct(np.nanmean(pdms)), interval(*hierarchical_ci(pdms))]
        record = {"cell": cell.name, "pdms": float(np.nanmean(pdms))}
        for mode in modes:
            metric = closed_loop_metric(mode)
            score = _matrix(cell, metric, "score", tokens)
            unscored = np.isnan(score)  # none left by _tokens; kept as a guard
            infractions = _rate(_matrix(cell, metric, "first_infraction_s", tokens))
            collisions = (_matrix(cell, metric, "no_at_fault_collisions", tokens) < 1).astype(float)
            off_road = (_matrix(cell, metric, "drivable_area_compliance", tokens) < 1).astype(float)
            for rate in (infractions, collisions, off_road):
                rate[unscored] = np.nan
            progress = _matrix(cell, metric, "progress_ratio", tokens)
            row += [pct(np.nanmean(score)), interval(*hierarchical_ci(score)),
                    pct(np.nanmean(infractions)), pct(np.nanmean(collisions)),
                    pct(np.nanmean(off_road)),
                    pct(np.nanmean(progress))]  # fmt: skip
            record |= {f"cl_score_{mode}": float(np.nanmean(score)),
                       f"infraction_rate_{mode}": float(np.nanmean(infractions)),
                       f"collision_rate_{mode}": float(np.nanmean(collisions)),
                       f"off_road_rate_{mode}": float(np.nanmean(off_road)),
                       f"progress_ratio_{mode}": float(np.nanmean(progress))}  # fmt: skip
        rows.append(row)
        csv_rows.append(record)
    seconds = experiment.grid.get("closed_loop", {})
    seconds = seconds.get("seconds", 15) if isinstance(seconds, dict) else 15
    caption = (
        f"Scores ×100 on {len(tokens)} scenes shared by every row. PDMS: NAVSIM v1, open loop "
        f"(a 4 s plan against non-reactive traffic). CL score: {seconds:g} s episodes in "
        "SUMO, the planner replanning every 0.5 s, scored as nuPlan's closed-loop score "
        "(docs/closed_loop.md); reactive: SUMO's drivers react to the ego; log-replay: they "
        "follow the original simulation. Infractions: an at-fault collision, leaving the "
        "drivable area, driving against traffic or through a red light. A scene where any "
        "row's episode crashed SUMO (no metrics; summary.json counts it in end_reasons) is "
        "left out of every row. † privileged "
        "(map, route, agents; the human row drives the logged path)."
    )  # fmt: skip
    return Table(title="Open-loop PDMS against closed-loop driving", caption=caption,
                 header=header, rows=rows, csv_rows=csv_rows, notes=[caption])  # fmt: skip


def _rank_correlations(pdms: np.ndarray, cl: np.ndarray) -> tuple[float, float]:
    from scipy.stats import kendalltau, spearmanr

    if len(pdms) < 3 or np.ptp(pdms) == 0 or np.ptp(cl) == 0:
        return math.nan, math.nan
    return float(spearmanr(pdms, cl).statistic), float(kendalltau(pdms, cl).statistic)


def _per_scene(pdms: np.ndarray, cl: np.ndarray) -> float:
    from scipy.stats import spearmanr

    a, b = pdms.ravel(), cl.ravel()
    keep = ~(np.isnan(a) | np.isnan(b))
    if keep.sum() < 3 or np.ptp(a[keep]) == 0 or np.ptp(b[keep]) == 0:
        return math.nan
    return float(spearmanr(a[keep], b[keep]).statistic)


def correlations(experiment: Experiment, mode: str) -> dict[str, float] | None:
    """ρ, τ across planners and ρ per scene with scene-bootstrap 95 % intervals."""
    cells = driven(experiment)
    tokens = _tokens(cells, [mode])
    if len(cells) < 3 or not tokens:
        return None
    metric = closed_loop_metric(mode)
    # (cells, scenes): each cell's per-scene mean over its seeds
    pdms = np.stack([np.nanmean(_matrix(c, "pdms", "score", tokens), axis=0) for c in cells])
    cl = np.stack([np.nanmean(_matrix(c, metric, "score", tokens), axis=0) for c in cells])
    rho, tau = _rank_correlations(pdms.mean(axis=1), cl.mean(axis=1))
    scene = _per_scene(pdms, cl)
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    draws = {"rho": [], "tau": [], "scene": []}
    for _ in range(CORRELATION_SAMPLES):
        pick = rng.integers(0, len(tokens), len(tokens))
        r, t = _rank_correlations(pdms[:, pick].mean(axis=1), cl[:, pick].mean(axis=1))
        draws["rho"].append(r)
        draws["tau"].append(t)
        draws["scene"].append(_per_scene(pdms[:, pick], cl[:, pick]))
    out = {"planners": len(cells), "scene_count": len(tokens), "spearman": rho, "kendall": tau,
           "per_scene_spearman": scene}  # fmt: skip
    for key, name in (("rho", "spearman"), ("tau", "kendall"), ("scene", "per_scene_spearman")):
        values = np.asarray(draws[key], float)
        values = values[~np.isnan(values)]
        low, high = np.percentile(values, [2.5, 97.5]) if len(values) else (math.nan, math.nan)
        out[f"{name}_ci95"] = [float(low), float(high)]
    return out


def _corr(value: float) -> str:
    return "–" if math.isnan(value) else f"{value:+.2f}"


def correlation_table(experiment: Experiment) -> Table | None:
    cells = driven(experiment)
    rows, csv_rows = [], []
    for mode in _modes(cells):
        found = correlations(experiment, mode)
        if found is None:
            continue
        rows.append([
            mode, str(found["planners"]), str(found["scene_count"]),
            _corr(found["spearman"]), _ci(found["spearman_ci95"]),
            _corr(found["kendall"]), _ci(found["kendall_ci95"]),
            _corr(found["per_scene_spearman"]), _ci(found["per_scene_spearman_ci95"]),
        ])  # fmt: skip
        csv_rows.append({"mode": mode, **{k: v for k, v in found.items() if "ci95" not in k},
                         **{f"{k}_low": v[0] for k, v in found.items() if "ci95" in k},
                         **{f"{k}_high": v[1] for k, v in found.items() if "ci95" in k}})  # fmt: skip
    if not rows:
        return None
    caption = (
        "Rank correlation between open-loop PDMS and the closed-loop score. Across planners: "
        "Spearman's ρ and Kendall's τ of the planners' means (every row of the table above, "
        "privileged ones included); per scene: Spearman's ρ of (scene, planner) pairs. "
        f"95% intervals: {CORRELATION_SAMPLES} resamples of the scenes, every mean "
        "recomputed. With a handful of planners an interval across planners is wide."
    )  # fmt: skip
    return Table(
        title="Does open-loop PDMS rank closed-loop driving?", caption=caption,
        header=["Mode", "Planners", "Scenes", "Spearman ρ", "95% CI", "Kendall τ", "95% CI",
                "Per-scene ρ", "95% CI"],
        rows=rows, csv_rows=csv_rows, notes=[caption],
    )  # fmt: skip


def _ci(pair: list[float]) -> str:
    low, high = pair
    return "–" if math.isnan(low) else f"[{low:+.2f}, {high:+.2f}]"


def closed_loop_tables(experiment: Experiment) -> list[Table]:
    """The comparison and correlation tables, or none when no cell was driven."""
    tables = [comparison_table(experiment), correlation_table(experiment)]
    return [t for t in tables if t is not None]
