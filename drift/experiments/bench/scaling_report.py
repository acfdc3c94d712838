"""``drift-bench scaling``'s outputs from its report (drift/experiments/bench/scaling.py):
``<name>.json`` (the measurements and fits), ``<name>.md`` / ``.csv`` / ``.tex`` (the tables) and
``figures/<name>.png``, all written from the JSON alone (:func:`build_scaling_report`), so the
tables re-derive from the committed JSON byte for byte."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from drift.data.atomic import atomic_write_bytes, atomic_write_json
from drift.experiments.bench.scaling import STEPS

COLUMNS = ("step", "n", "work_s", "process_wall_s", "process_cpu_s", "peak_rss_mb", "detail")


def _detail(step: str, m: dict) -> str:
    if step.startswith("build"):
        return f"{m['scenes']} scenes of {m['candidates']} candidates, {m['disk_mb']:.1f} MB"
    if step == "train":
        stages = ", ".join(f"{k} {v:.1f} s" for k, v in sorted(m["stage_s"].items()))
        return (f"{m['steps_per_epoch']} steps/epoch at batch {m['batch_size']}, {stages}, "
                f"{m['threads']} thread(s)")  # fmt: skip
    if step == "score":
        return f"{m['scenes']} scenes, {m['workers']} worker(s), predict {m['predict_s']:.1f} s"
    return ""


def rows(report: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per measurement, in the order they ran per size."""
    out = []
    for step, points in report["measurements"].items():
        for m in points:
            out.append({"step": step, "n": m["n"], "work_s": m["work_s"],
                        "process_wall_s": m["process_wall_s"],
                        "process_cpu_s": m["process_cpu_s"], "peak_rss_mb": m["peak_rss_mb"],
                        "detail": _detail(step, m)})  # fmt: skip
    return sorted(out, key=lambda r: (STEPS.index(r["step"]), r["n"]))


def machine_line(report: dict[str, Any]) -> str:
    m = report["machine"]
    load = m.get("load_average") or [None]
    end = m.get("load_average_end") or [None]
    fmt = lambda v: "–" if v is None else f"{v:.1f}"  # noqa: E731
    return (f"{m['cpu_model'] or m['processor']}, {m['usable_cpus']} of {m['cpu_count']} CPUs "
            f"usable, Python {m['python']}; 1-min load average {fmt(load[0])} at the start, "
            f"{fmt(end[0])} at the end")  # fmt: skip


def _number(value: float, unit: str) -> str:
    if value <= 0:
        return "–"  # a fit falling below zero there: no estimate
    if unit == "s" and value >= 3600:
        return f"{value / 3600:.1f} h"
    if unit == "s" and value >= 120:
        return f"{value / 60:.1f} min"
    if unit == "MB" and value >= 4096:
        return f"{value / 1024:.1f} GB"
    return f"{value:.3g} {unit}"


def command(report: dict[str, Any], name: str) -> str:
    a = report["command_args"]
    parts = [
        f"drift-bench scaling --sizes {','.join(map(str, a['sizes']))}",
        f"--profile {a['profile']}",
        f"--workers {a['workers']}",
        f"--threads {a['threads']}",
    ]
    if tuple(a["steps"]) != STEPS:
        parts.append(f"--steps {','.join(a['steps'])}")
    parts += [f"--set {o}" for o in a["overrides"]] + [f"--out reports/{name}.md"]
    return " ".join(parts)


def markdown(report: dict[str, Any], name: str) -> str:
    """The tables and the verdicts, from the report alone."""
    lines = [
        "# How cost grows with the number of scenes",
        "",
        f"Protocol {report['protocol']}, {report['created']}; {machine_line(report)}. "
        f"All steps ran in {report['total_wall_s'] / 60:.1f} min, each in a fresh process "
        "(drift/experiments/bench/scaling.py). Made by:",
        "",
        f"    {command(report, name)}",
        "",
        f"![cost against scenes](figures/{name}.png)",
        "",
        "## Measurements",
        "",
        "work: the step's own seconds (imports excluded); process: wall and CPU of its process "
        "with the workers and SUMO it ran (imports included); peak RSS: the largest of them.",
        "",
        "| step | scenes | work | process wall | process CPU | peak RSS | detail |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows(report):
        lines.append(f"| {r['step']} | {r['n']} | {r['work_s']:.1f} s | "
                     f"{r['process_wall_s']:.1f} s | {r['process_cpu_s']:.1f} s | "
                     f"{r['peak_rss_mb']:.0f} MB | {r['detail']} |")  # fmt: skip
    lines += [
        "",
        "## Fits and extrapolation",
        "",
        "linear: a + b·n; power: c·n^k; capped (the prior only): a + b·n·min(n, 4096); flat: "
        "the largest value (memory that did not grow). Preferred: linear (a fixed plus a "
        "per-scene cost), power only where the points grow faster than linearly and fit it "
        "twice as well, capped for the prior (its candidate cap), flat for memory that did not "
        "grow (drift/experiments/bench/scaling_fit.py choose). Time is wall seconds, so a "
        "loaded machine inflates it: compare the process CPU column. The extrapolations reach "
        "10–100× beyond the largest measured size: an order of magnitude, not a promise.",
        "",
        "| quantity | linear | power | target | linear → | power → | preferred → |",
        "|---|---|---|---|---|---|---|",
    ]
    for f in report["fits"]:
        lin, pw, unit = f["fits"]["linear"], f["fits"]["power"], f["unit"]
        ext = f["extrapolated"]
        lines.append(
            f"| {f['label']} | {lin['intercept']:.3g} + {lin['slope']:.3g}·n | "
            f"{pw['coefficient']:.3g}·n^{pw['exponent']:.2f} | {f['target']} "
            f"({f['target_scenes']:,}) | {_number(ext['linear'], unit)} | "
            f"{_number(ext['power'], unit)} | {_number(ext[f['preferred']], unit)} "
            f"({f['preferred']}) |"
        )
    lines += ["", "## Where the curve is not linear, and why", ""]
    for f in report["fits"]:
        lines.append(f"- **{f['label']}**: {f['shape']}. Why: {f['cause']}.")
    return "\n".join(lines) + "\n"


def csv_text(report: dict[str, Any]) -> str:
    out = [",".join(COLUMNS)]
    for r in rows(report):
        values = [r["step"], str(r["n"])] + [f"{r[c]:.3f}" for c in COLUMNS[2:6]]
        out.append(",".join(values + [f'"{r["detail"]}"']))
    return "\n".join(out) + "\n"


def tex_text(report: dict[str, Any]) -> str:
    out = ["\\begin{tabular}{lrrrr}", "\\toprule",
           "step & scenes & work (s) & process CPU (s) & peak RSS (MB) \\\\", "\\midrule"]  # fmt: skip
    for r in rows(report):
        out.append(f"{r['step'].replace('_', chr(92) + '_')} & {r['n']} & {r['work_s']:.1f} & "
                   f"{r['process_cpu_s']:.1f} & {r['peak_rss_mb']:.0f} \\\\")  # fmt: skip
    return "\n".join(out + ["\\bottomrule", "\\end{tabular}"]) + "\n"


def figure(report: dict[str, Any], path: Path) -> None:
    """Three log-log panels (time of the builds, prior and scorer; training per epoch; peak
    RSS) with each preferred fit drawn on to its target size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from drift.experiments.bench.scaling_fit import predict

    panels = {"time": [], "train": [], "memory": []}
    for f in report["fits"]:
        key = "memory" if f["unit"] == "MB" else "train" if f["step"] == "train" else "time"
        panels[key].append(f)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    titles = {"time": "build, prior, scoring (s)", "train": "training, 1 epoch per stage (s)",
              "memory": "peak RSS (MB)"}  # fmt: skip
    for ax, (key, fits) in zip(axes, panels.items(), strict=True):
        for f in fits:
            n = np.array(f["sizes"])
            line = ax.plot(n, f["values"], "o", label=f["label"])[0]
            grid = np.geomspace(n.min(), f["target_scenes"], 60)
            model, fit = f["preferred"], f["fits"][f["preferred"]]
            ax.plot(grid, [predict(model, fit, g) for g in grid], "--", color=line.get_color())
            ax.plot([f["target_scenes"]], [f["extrapolated"][model]], "x", color=line.get_color())
        for size, label in ((12146, "navtest"), (103288, "navtrain")):
            ax.axvline(size, color="0.8", lw=0.8)
            ax.text(size, 1, label, rotation=90, va="bottom", ha="right", fontsize=7,
                    transform=ax.get_xaxis_transform(), color="0.5")  # fmt: skip
        ax.set(xscale="log", yscale="log", xlabel="scenes", title=titles[key])
        ax.legend(fontsize=7)
    fig.suptitle(f"{report['protocol']}: {machine_line(report)}", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def build_scaling_report(source: str | Path, out_dir: str | Path) -> list[Path]:
    """``<name>.md``, ``.csv``, ``.tex`` and ``figures/<name>.png`` in ``out_dir`` from the
    JSON ``source`` (``<name>.json``); returns the paths written."""
    source, out_dir = Path(source), Path(out_dir)
    report = json.loads(source.read_text())
    name = source.stem
    written = []
    for suffix, text in ((".md", markdown(report, name)), (".csv", csv_text(report)),
                         (".tex", tex_text(report))):  # fmt: skip
        path = out_dir / f"{name}{suffix}"
        atomic_write_bytes(path, text.encode())
        written.append(path)
    png = out_dir / "figures" / f"{name}.png"
    figure(report, png)
    return written + [png]


def write_scaling_report(report: dict[str, Any], out_md: str | Path) -> list[Path]:
    """The JSON beside ``out_md`` (``reports/scaling.md`` → ``reports/scaling.json``), then every
    output from it."""
    out_md = Path(out_md)
    source = out_md.with_suffix(".json")
    atomic_write_json(source, report)
    return [source, *build_scaling_report(source, out_md.parent)]


def format_scaling(report: dict[str, Any]) -> str:
    """A few lines for the terminal: each quantity's shape and its extrapolation."""
    lines = [f"drift-bench scaling ({report['protocol']}): sizes "
             f"{','.join(map(str, report['command_args']['sizes']))} in "
             f"{report['total_wall_s'] / 60:.1f} min", f"machine: {machine_line(report)}"]  # fmt: skip
    for f in report["fits"]:
        value = _number(f["extrapolated"][f["preferred"]], f["unit"])
        lines.append(f"  {f['label']}: {f['shape']}; at {f['target']} "
                     f"({f['target_scenes']:,} scenes) ≈ {value} ({f['preferred']} fit)")  # fmt: skip
    return "\n".join(lines)
