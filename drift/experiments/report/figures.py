"""The report's figures (ARCHITECTURE.md "Reports"): PNG files at 150 dpi, matplotlib Agg.

* ``proposals_figure``: paper Fig. 3, BEV panels with the final plan, the expert trajectory and
  the decoder proposals coloured by their drift intensity α.
* ``pick_scenes``: a deterministic choice of informative scenes for that figure.
* ``curve_figure``: PDMS against a swept quantity (α mix, proposal count K) with 95 % intervals.

The unconditional prior sets (paper Fig. 2) are drawn by :func:`drift.data.prior.file.draw_prior`.
Every figure has a fixed pixel size (no tight bounding box): ``figsize × DPI``.
About 400 lines: the Fig. 3 panels share one window, one α colouring and one legend, so their
helpers stay beside the figure they serve rather than in a module of their own.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from drift.data.atomic import atomic_write_with
from drift.data.cache import SceneCache
from drift.data.predictions import load_predictions
from drift.data.show import draw_bev, plt
from drift.errors import DriftError

DPI = 150
PANEL_IN = (3.4, 4.6)  # width, height of one BEV panel in inches
PANEL_TITLE_IN = 0.4  # extra height for the figure title
COLORBAR_IN = 0.9  # extra width when the proposals are coloured by a continuous α colormap
MAX_COLUMNS = 5  # up to this many panels sit in one row (the paper's Fig. 3 has five)
CURVE_IN = (6.4, 4.2)
FORWARD_M = (-10.0, 60.0)  # default BEV window: metres behind / ahead of the ego
HALF_WIDTH_M = 20.0  # default lateral half-width of the BEV window
MARGIN_M = 5.0  # the window grows to keep every trajectory this far from its edge
MAX_ALPHA_GROUPS = 4  # up to this many distinct α get their own colour and legend entry
ALPHA_GROUP_COLORS = ("#ff7f0e", "#9467bd", "#17becf", "#8c564b")  # low α → high α
ALPHA_CMAP = "plasma"
PLAN_COLOR = "#d62728"  # paper Fig. 3: planned trajectory red solid, GT green dashed
PICK_COMMANDS = ("left", "straight", "right")


def save_png(fig: Any, out_png: str | Path) -> Path:
    """Write ``fig`` as a PNG at DPI atomically and close it (every report figure)."""
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_with(out, lambda handle: fig.savefig(handle, format="png", dpi=DPI))
    plt.close(fig)
    return out


def _rows_by_token(predictions: dict[str, np.ndarray]) -> dict[str, int]:
    return {str(t): i for i, t in enumerate(predictions["tokens"])}


def _proposal_alpha(
    predictions: dict[str, np.ndarray], row: int, k: int, path: Path
) -> np.ndarray | None:
    """(K,) α of one scene's proposals, or None when the file does not record it."""
    alpha = predictions.get("proposal_alpha")
    if alpha is None:
        return None
    alpha = np.asarray(alpha, dtype=np.float64)
    if alpha.ndim == 2:  # (N, K): per-scene α rows
        alpha = alpha[row]
    if alpha.shape != (k,):
        raise DriftError(
            f"{path}: proposal_alpha has shape {predictions['proposal_alpha'].shape}, "
            f"need ({k},) for {k} proposals"
        )
    return alpha


def _grid(n: int, ncols: int | None) -> tuple[int, int]:
    cols = ncols or (n if n <= MAX_COLUMNS else math.ceil(n / 2))
    cols = max(1, min(cols, n))
    return math.ceil(n / cols), cols


def proposals_figure(
    scenes_dir: str | Path,
    predictions_path: str | Path,
    tokens: Sequence[str],
    out_png: str | Path,
    title: str | None = None,
    ncols: int | None = None,
) -> Path:
    """Paper Fig. 3: one BEV panel per scene with the planner's output.

    Each panel shows the scene's map and agents (:func:`drift.data.show.draw_bev`: road, route
    lanes and centerline, agents with their past, the ego box), the K decoder proposals as thin
    lines coloured by their drift intensity α (one colour and legend entry per α when there are
    at most four distinct α, else a colormap with a colorbar "drift intensity α"; grey when the
    file records no α), the expert (human) 4 s trajectory as a green dashed line and the final
    plan (``poses``) as a red solid line. The window is the ego's local frame, heading up,
    at least −10 … 60 m forward and ±20 m lateral, grown where a trajectory would leave it
    (all panels share it) and then to the panel's shape, so the equal-aspect map fills it. A predictions file without proposals draws plan and expert only and says
    "no proposals" in the panel titles. Panels sit in one row up to five scenes, else in two
    rows (``ncols`` overrides). Returns the PNG path.
    """
    tokens = [str(t) for t in tokens]
    if not tokens:
        raise DriftError("proposals_figure: no tokens to draw")
    predictions_path = Path(predictions_path)
    predictions = load_predictions(predictions_path)
    rows_of = _rows_by_token(predictions)
    missing = [t for t in tokens if t not in rows_of]
    if missing:
        raise DriftError(
            f"{predictions_path}: no prediction for token {missing[0]} "
            f"({len(missing)} of {len(tokens)} requested tokens missing)"
        )
    cache = SceneCache(scenes_dir)
    panels = _gather_panels(cache, predictions, rows_of, tokens, predictions_path)
    forward, half_width = _window(panels)
    alphas = [p["alpha"] for p in panels if p["alpha"] is not None]
    distinct = np.unique(np.concatenate(alphas)) if alphas else np.zeros(0)
    grouped = len(distinct) <= MAX_ALPHA_GROUPS
    norm = cmap = None
    if not grouped:
        from matplotlib.colors import Normalize

        norm = Normalize(vmin=float(distinct.min()), vmax=float(distinct.max()))
        cmap = plt.get_cmap(ALPHA_CMAP)

    nrows, cols = _grid(len(panels), ncols)
    width = cols * PANEL_IN[0] + (0 if grouped else COLORBAR_IN)
    height = nrows * PANEL_IN[1] + (PANEL_TITLE_IN if title else 0)
    fig, axes = plt.subplots(
        nrows, cols, figsize=(width, height), dpi=DPI, squeeze=False, layout="constrained"
    )
    for i, (ax, p) in enumerate(zip(axes.flat, panels, strict=False)):
        draw_bev(ax, cache, p["token"])
        if p["proposals"] is not None:
            _draw_proposals(ax, p["proposals"], p["alpha"], distinct if grouped else None,
                            norm, cmap)  # fmt: skip
        _draw_plan(ax, p, half_width, forward, legend=i == 0)
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    if not grouped:
        from matplotlib.cm import ScalarMappable

        mappable = ScalarMappable(norm=norm, cmap=cmap)
        bar = fig.colorbar(mappable, ax=axes.ravel().tolist(), shrink=0.8, pad=0.02)
        bar.set_label("drift intensity α")
    if title:
        fig.suptitle(title, fontsize=11)
    _fill_panels(fig, list(axes.flat)[: len(panels)], half_width, forward)
    return save_png(fig, out_png)


def _gather_panels(cache: SceneCache, predictions: dict[str, np.ndarray],
                   rows_of: dict[str, int], tokens: list[str],
                   predictions_path: Path) -> list[dict[str, Any]]:  # fmt: skip
    """Each panel's scene, plan, expert, proposals and α, gathered first: the window and the
    α colouring are shared by all panels."""
    proposals = predictions.get("proposals")
    has_proposals = proposals is not None and proposals.shape[1] > 0
    panels = []
    for token in tokens:
        row = rows_of[token]
        scene = cache.scene(token)
        props = np.asarray(proposals[row], dtype=np.float64) if has_proposals else None
        alpha = (
            _proposal_alpha(predictions, row, props.shape[0], predictions_path)
            if props is not None
            else None
        )
        panels.append(
            {
                "token": token,
                "scene": scene,
                "plan": np.asarray(predictions["poses"][row], dtype=np.float64),
                "expert": scene.human_trajectory().astype(np.float64),
                "proposals": props,
                "alpha": alpha,
            }
        )
    return panels


def _window(panels: list[dict[str, Any]]) -> tuple[tuple[float, float], float]:
    """(forward range, lateral half width) in metres: the minimum window, grown where a
    trajectory of any panel would leave it."""
    points = [np.zeros((1, 2))]
    for p in panels:
        points += [p["plan"][:, :2], p["expert"][:, :2]]
        if p["proposals"] is not None:
            points.append(p["proposals"].reshape(-1, 2))
    xy = np.concatenate(points)
    xy = xy[np.isfinite(xy).all(axis=1)]
    forward = (
        min(FORWARD_M[0], float(xy[:, 0].min()) - MARGIN_M),
        max(FORWARD_M[1], float(xy[:, 0].max()) + MARGIN_M),
    )
    half_width = max(HALF_WIDTH_M, float(np.abs(xy[:, 1]).max()) + MARGIN_M)
    return forward, half_width


def _draw_proposals(ax: Any, props: np.ndarray, alpha: np.ndarray | None,
                    groups: np.ndarray | None, norm: Any, cmap: Any) -> None:  # fmt: skip
    """The K proposals: grey without α; one colour and legend entry per α of ``groups``; else
    coloured by the colormap (the figure's colorbar)."""
    if alpha is None:
        for traj in props:
            ax.plot(-traj[:, 1], traj[:, 0], color="#7f7f7f", lw=0.6, alpha=0.7, zorder=9.5)
        ax.plot([], [], color="#7f7f7f", lw=0.8, label=f"proposals ({len(props)})")
    elif groups is not None:
        for g, value in enumerate(groups):
            chosen = props[np.isclose(alpha, value)]
            color = ALPHA_GROUP_COLORS[g]
            for traj in chosen:
                ax.plot(-traj[:, 1], traj[:, 0], color=color, lw=0.6, alpha=0.75,
                        zorder=9.5)  # fmt: skip
            if len(chosen):
                ax.plot([], [], color=color, lw=0.8,
                        label=f"proposals α = {value:g} ({len(chosen)})")  # fmt: skip
    else:
        for traj, a in zip(props, alpha, strict=True):
            ax.plot(-traj[:, 1], traj[:, 0], color=cmap(norm(a)), lw=0.6, alpha=0.75,
                    zorder=9.5)  # fmt: skip


def _draw_plan(ax: Any, p: dict[str, Any], half_width: float, forward: tuple[float, float],
               legend: bool) -> None:  # fmt: skip
    """The final plan, the window, the panel title; the legend on the first panel only."""
    props = p["proposals"]
    plan = p["plan"]
    ax.plot(-plan[:, 1], plan[:, 0], color=PLAN_COLOR, lw=2.2, marker="o", ms=2.5,
            zorder=12, label="final plan")  # fmt: skip
    ax.set_xlim(-half_width, half_width)
    ax.set_ylim(*forward)
    error = float(np.linalg.norm(plan[:, :2] - p["expert"][:, :2], axis=1).mean())
    detail = f"{len(props)} proposals" if props is not None else "no proposals"
    ax.set_title(
        f"{p['token']}  {p['scene'].command}\n{detail}, plan–expert ADE {error:.2f} m",
        fontsize=8,
    )
    if legend:
        handles, labels = ax.get_legend_handles_labels()
        rename = {"human 4 s": "expert (human) 4 s"}
        keep = [(h, rename.get(lab, lab)) for h, lab in zip(handles, labels, strict=True)
                if lab != "red lane connector"]  # fmt: skip
        ax.legend(*zip(*keep, strict=True), loc="lower left", fontsize=6, framealpha=0.85)
    elif ax.get_legend() is not None:
        ax.get_legend().remove()


def _fill_panels(
    fig: Any, axes: list[Any], half_width: float, forward: tuple[float, float]
) -> None:
    """Grow each panel's window (never shrink it) to the shape of its layout box, so the
    equal-aspect map fills the panel: wider lateral view or farther forward view."""
    fig.draw_without_rendering()  # runs the constrained layout
    width_in, height_in = fig.get_size_inches()
    for ax in axes:
        box = ax.get_position(original=True)
        ratio = (box.width * width_in) / max(box.height * height_in, 1e-9)
        span_x, span_y = 2 * half_width, forward[1] - forward[0]
        if span_x / span_y < ratio:
            half = span_y * ratio / 2
            ax.set_xlim(-half, half)
        else:
            ax.set_ylim(forward[0], forward[0] + span_x / ratio)


def _endpoint_spread(proposals: np.ndarray) -> float:
    """RMS distance of the proposals' 4 s endpoints to their centroid (metres)."""
    ends = proposals[:, -1, :2]
    ends = ends[np.isfinite(ends).all(axis=1)]
    if len(ends) < 2:
        return 0.0
    return float(np.sqrt(((ends - ends.mean(axis=0)) ** 2).sum(axis=1).mean()))


def pick_scenes(
    scenes_dir: str | Path, predictions_path: str | Path, n: int = 4, seed: int = 0
) -> list[str]:
    """A deterministic choice of ``n`` informative scenes for :func:`proposals_figure`.

    Candidates are the tokens in both the cache and the predictions file. Each gets a score:
    the spread of its proposal endpoints (RMS distance to their centroid), or, when the file
    has no proposals, the lateral offset of the expert's 4 s endpoint (turns and lane changes
    first). The first picks are the best-scored scene of each driving command (left,
    straight, right, when present); the remaining slots go to the best-scored scenes left,
    whatever their command. Ties are broken by a ``seed``-dependent order, so the same inputs
    and seed always give the same list (in pick order).
    """
    if n <= 0:
        return []
    predictions = load_predictions(predictions_path)
    rows_of = _rows_by_token(predictions)
    cache = SceneCache(scenes_dir)
    candidates = [t for t in cache.tokens if t in rows_of]
    if not candidates:
        raise DriftError(f"{predictions_path}: no token in common with the cache {scenes_dir}")
    proposals = predictions.get("proposals")
    use_proposals = proposals is not None and proposals.shape[1] > 1
    scores, commands = {}, {}
    for token in candidates:
        scene = cache.scene(token)
        commands[token] = scene.command
        if use_proposals:
            scores[token] = _endpoint_spread(np.asarray(proposals[rows_of[token]], np.float64))
        else:
            scores[token] = float(abs(scene.human_trajectory()[-1, 1]))
    tiebreak = np.random.default_rng(seed).permutation(len(candidates))
    ranked = [
        candidates[i]
        for i in sorted(range(len(candidates)), key=lambda i: (-scores[candidates[i]], tiebreak[i]))
    ]
    picked: list[str] = []
    for command in PICK_COMMANDS:
        best = next((t for t in ranked if commands[t] == command), None)
        if best is not None and len(picked) < n:
            picked.append(best)
    picked += [t for t in ranked if t not in picked][: n - len(picked)]
    return picked


def _finite(value: Any) -> bool:
    return value is not None and np.isfinite(float(value))


def curve_figure(
    rows: Sequence[dict[str, Any]],
    x: str,
    out_png: str | Path,
    xlabel: str,
    title: str,
    categorical: bool = False,
) -> Path:
    """PDMS against a swept quantity, one line per series, with 95 % interval error bars.

    Each row has the swept value under the key ``x`` (a number, or a label such as
    ``"0.5:32+0.9:16"`` when ``categorical``), ``pdms``, ``ci_low``, ``ci_high`` and optionally
    ``series`` (e.g. "full model"; rows without one form a single unnamed line). Categorical
    values are placed in their first-appearance order, with series side by side; numeric
    values are sorted and drawn on a log2 axis when they span more than 8× (proposal counts
    K = 1 … 64). A row whose interval is missing or NaN is drawn as a point without a bar; a
    NaN PDMS leaves a gap. Used for "PDMS against α mix" and "PDMS against proposal count K".
    Returns the PNG path.
    """
    if not rows:
        raise DriftError(f"curve_figure: no rows to draw for {title!r}")
    for r in rows:
        if x not in r or "pdms" not in r:
            raise DriftError(f"curve_figure: row {r} lacks {x!r} or 'pdms'")
    series: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        series.setdefault(str(r.get("series") or ""), []).append(r)
    fig, ax = plt.subplots(figsize=CURVE_IN, dpi=DPI, layout="constrained")
    labels: list[str] = []
    if categorical:
        for r in rows:
            if str(r[x]) not in labels:
                labels.append(str(r[x]))
    else:
        values = np.array([float(r[x]) for r in rows])
        positive = values[np.isfinite(values) & (values > 0)]
        log2 = len(positive) == len(values) and positive.max() / positive.min() > 8
        if log2:
            ax.set_xscale("log", base=2)
    width = 0.6 / max(len(series), 1)
    colors = plt.get_cmap("tab10")
    for s, (name, items) in enumerate(series.items()):
        if categorical:
            offset = (s - (len(series) - 1) / 2) * width if len(series) > 1 else 0.0
            xs = np.array([labels.index(str(r[x])) + offset for r in items])
            order = np.argsort(xs, kind="stable")
        else:
            xs = np.array([float(r[x]) for r in items])
            order = np.argsort(xs, kind="stable")
        items = [items[i] for i in order]
        xs = xs[order]
        pdms = np.array([float(r["pdms"]) if _finite(r["pdms"]) else np.nan for r in items])
        low = np.array([float(r["ci_low"]) if _finite(r.get("ci_low")) else np.nan for r in items])
        high = np.array(
            [float(r["ci_high"]) if _finite(r.get("ci_high")) else np.nan for r in items]
        )
        color = colors(s % 10)
        ax.plot(xs, pdms, color=color, marker="o", ms=5, lw=1.5, label=name or None)
        bars = np.isfinite(low) & np.isfinite(high) & np.isfinite(pdms)
        if bars.any():
            yerr = np.vstack([pdms[bars] - low[bars], high[bars] - pdms[bars]]).clip(min=0)
            ax.errorbar(xs[bars], pdms[bars], yerr=yerr, fmt="none", ecolor=color, elinewidth=1.2,
                        capsize=4)  # fmt: skip
    if categorical:
        ax.set_xticks(range(len(labels)))
        long = max(len(label) for label in labels) > 8 or len(labels) > 6
        ax.set_xticklabels(labels, rotation=25 if long else 0, ha="right" if long else "center",
                           rotation_mode="anchor", fontsize=8)  # fmt: skip
        ax.set_xlim(-0.5, len(labels) - 0.5)
    else:
        ticks = np.unique(values[np.isfinite(values)])
        if len(ticks) <= 12:
            ax.set_xticks(ticks)
            ax.set_xticklabels([f"{v:g}" for v in ticks])
            ax.minorticks_off()
    ax.set_xlabel(xlabel)
    ax.set_ylabel("PDMS (bars: 95% interval)")
    ax.set_title(title, fontsize=10)
    ax.grid(True, alpha=0.3)
    if any(series):
        ax.legend(fontsize=8, framealpha=0.85)
    return save_png(fig, out_png)
