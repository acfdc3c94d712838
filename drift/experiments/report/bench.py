"""drift-bench results (latency and train throughput JSON files) rendered as report tables."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from drift.data.atomic import atomic_write_bytes
from drift.errors import DriftError
from drift.experiments.report.render import csv_text, latex, markdown
from drift.experiments.report.tables import Table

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
