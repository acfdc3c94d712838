"""A latency report summarized: diffusion / drift ratios and the printed table."""

from __future__ import annotations

from typing import Any

from drift.experiments.bench.protocol import PARTS, hardware_line


def ratios(report: dict[str, Any]) -> list[dict[str, Any]]:
    """diffusion / drift median ratios for every column both have at the same K (results and
    K sweep)."""
    out = []
    for kind in ("results", "k_sweep"):
        rows = {(r["generator"], r["part"], r["compile"], r["precision"], r["proposals"]): r
                for r in report[kind] if r["status"] == "ok"}  # fmt: skip
        for (gen, part, mode, precision, k), row in rows.items():
            if gen != "drift":
                continue
            other = None
            for (g2, p2, m2, pr2, k2), row2 in rows.items():
                if g2 == "diffusion" and (p2, m2, pr2, k2) == (part, mode, precision, k):
                    other = row2  # the same K only (trained runs may differ)
            if other is not None:
                out.append({"table": kind, "part": part, "compile": mode, "precision": precision,
                            "proposals": k, "drift_ms": row["median_ms"],
                            "diffusion_ms": other["median_ms"],
                            "diffusion_over_drift": other["median_ms"] / row["median_ms"]})  # fmt: skip
    return out


# ---- the printed table ------------------------------------------------------------------------
def _cell(row: dict[str, Any] | None) -> str:
    if row is None:
        return "–"
    if row["status"] != "ok":
        return row["status"]
    return f"{row['median_ms']:.3f} ({row['p90_ms']:.3f})"


def format_latency(report: dict[str, Any]) -> str:
    """A readable summary: median (p90) ms per generator × part × column, the K sweep, ratios."""
    columns = [(m, p) for m in report["compile_modes"] for p in report["precisions"]]
    lines = [
        f"{report['protocol']}{' (QUICK: not protocol numbers)' if report['quick'] else ''}: "
        f"profile {report['profile']}, batch 1, {report['calls']} calls after "
        f"{report['warmup']} warm-up; {report['weights']}",
        f"hardware: {hardware_line(report)}",
        "median (p90) ms",
    ]
    header = f"{'generator':>12} {'part':>6} {'K':>3} " + " ".join(
        f"{m + '/' + p:>22}" for m, p in columns
    )
    lines.append(header)
    index = {(r["generator"], r["part"], r["compile"], r["precision"]): r
             for r in report["results"]}  # fmt: skip
    for name, info in report["generators"].items():
        for part in PARTS:
            cells = " ".join(f"{_cell(index.get((name, part, m, p))):>22}" for m, p in columns)
            lines.append(f"{name:>12} {part:>6} {info['proposals']:>3} {cells}")
    diffs = [r for r in report["results"] if r["status"] == "ok" and r.get("plan_max_diff_m")
             is not None and (r["compile"], r["precision"]) != ("eager", "fp32")]  # fmt: skip
    if diffs:
        worst = max(diffs, key=lambda r: r["plan_max_diff_m"])
        lines.append(
            f"largest plan difference to fp32 eager: {worst['plan_max_diff_m']:.2e} m "
            f"({worst['generator']} {worst['part']} {worst['compile']}/{worst['precision']})"
        )
    if report["k_sweep"]:
        lines.append("K sweep (module, eager fp32): median (p90) ms")
        names = list(dict.fromkeys(r["generator"] for r in report["k_sweep"]))
        lines.append(f"{'K':>5} " + " ".join(f"{n:>22}" for n in names))
        sweep = {(r["generator"], r["proposals"]): r for r in report["k_sweep"]}
        for k in report["k_sweep_values"]:
            lines.append(f"{k:>5} " + " ".join(f"{_cell(sweep.get((n, k))):>22}" for n in names))
    for r in report["ratios"]:
        if r["table"] == "results":
            lines.append(f"diffusion / drift, {r['part']} {r['compile']}/{r['precision']}: "
                         f"×{r['diffusion_over_drift']:.2f}")  # fmt: skip
    if report.get("flops"):
        from drift.experiments.bench.flops import flop_text

        for name, counts in report["flops"]["by_generator"].items():
            lines.append(f"FLOPs (FlopCounterMode, batch 1) {name}: module "
                         f"{flop_text(counts['module'])}, full {flop_text(counts['full'])}")  # fmt: skip
    failed = [c for c in report["compile"] if "failed" in c]
    for c in failed:
        lines.append(f"compile {c['mode']}/{c['precision']} {c['target']} failed: {c['failed']}")
    return "\n".join(lines)
