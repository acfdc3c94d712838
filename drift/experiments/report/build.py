"""drift-report's entry points: an experiment folder (or its report data) to .md / .tex / .csv
and figures; sweep and bench reports (the wandb copy of the tables: tracking.py)."""

from __future__ import annotations

from pathlib import Path

from drift.data.atomic import atomic_write_bytes
from drift.experiments.report.experiment import Experiment, common_tokens, load_experiment
from drift.experiments.report.render import csv_text, latex, markdown
from drift.experiments.report.tables import (
    bootstrap_mean,
    latency_table,
    metadata,
    robustness_table,
    scored_table,
)


def _figures(experiment: Experiment, out: Path) -> list[Path]:
    """Fig. 3 style proposals of the reference cell; PDMS curves for sweeps."""
    from drift.experiments.report import figures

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
        from drift.data.prior.file import prior_path  # the derived-data cache, not the train cache

        if train and (Path(train) / "manifest.json").exists() and prior_path(train).exists():
            path = figure_dir / f"{experiment.name}_prior.png"
            made.append(Path(prior_figure(train, path)))
    from drift.experiments.report.proposals import proposal_figures

    made += proposal_figures(experiment, figure_dir)  # none without proposal diagnostics
    made += _episode_figures(experiment, figure_dir)  # a grid with closed_loop (issue 18)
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


def _episode_figures(experiment: Experiment, figure_dir: Path) -> list[Path]:
    """The worst, median and best reactive episode of the reference cell and of PDM-Closed
    (drift/closed_loop/figures.py), when their episode files and scene cache are here."""
    from drift.closed_loop.figures import episode_figure, pick_episodes

    made = []
    reference = experiment.reference
    for cell in [c for c in experiment.done_cells() if c is reference or c.name == "pdm_closed"]:
        seed = cell.seeds[0]
        folder = experiment.root / cell.name / f"seed_{seed}" / "closed_loop" / "reactive"
        scenes = cell.records.get(seed, {}).get("scenes", {}).get(
            experiment.record["grid"].get("split", "test"))  # fmt: skip
        if not (folder / "episodes").is_dir() or not scenes or not Path(scenes).exists():
            continue
        path = figure_dir / f"{experiment.name}_episodes_{cell.name}.png"
        made.append(episode_figure(scenes, folder, pick_episodes(folder, 3), path,
                                   title=f"{cell.label}, closed loop (reactive)"))  # fmt: skip
    return made


def prior_figure(train_dir: str | Path, out: Path, scan: int = 500) -> str:
    """Fig. 2: the unconditional prior set of the first train scene (of the first ``scan``)
    whose set is full and whose expert turns the most: a set that shows the map's options."""
    from itertools import islice

    from drift.data.cache import SceneCache
    from drift.data.prior.file import draw_prior, load_prior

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
    from drift.experiments.report.report_data import (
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
    from drift.experiments.report.report_data import load_experiment_data, read_experiment_data

    data_path = Path(data_path)
    experiment, figures = load_experiment_data(read_experiment_data(data_path), data_path)
    out = Path(out)
    return write_tables(experiment, out, [out / f for f in figures])


def data_source(name: str) -> str:
    from drift.experiments.report.report_data import SUFFIX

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
    from drift.experiments.report.proposals import proposal_tables

    tables += proposal_tables(experiment)  # a grid with proposals: true (issue 16)
    from drift.experiments.report.closed_loop import closed_loop_tables

    tables += closed_loop_tables(experiment)  # a grid with closed_loop (issue 18)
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
