"""Closed-loop episode pictures (issue 18 item 4): BEV strips and GIFs from drift-sim's files.

``episode_figure`` draws one row per episode, a strip of moments over time (takeover, the
first infraction when there is one, evenly spaced others, the end), each panel in the frame of
the takeover pose (heading up) and the same window for every panel of a row, so the motion
reads left to right: the map, the driven path (solid up to the moment, faint after), the logged
human's path (dashed) and box at the moment (outline), the plan of every decision so far (thin;
the current one bold), the ego box, the other agents' boxes at the moment with two faded boxes
0.5 s and 1 s before, the lane connectors red at the moment, and the first infraction (a star)
once it has happened. ``pick_episodes``
chooses the worst, the median and the best score; ``episode_gif`` animates one episode at each
decision (Pillow, a matplotlib dependency). Inputs: ``OUT/episodes/<token>.{json,npz}`` as
drift/closed_loop/run.py writes them; the maps: the scene cache's MapLayers.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drift.closed_loop.episode import DECISION_STEPS, decision_steps
from drift.closed_loop.metrics import INFRACTIONS
from drift.closed_loop.planners import planner_label
from drift.closed_loop.run import EPISODES
from drift.data.atomic import atomic_open
from drift.data.cache import SceneCache
from drift.data.geometry import box_corners, global_to_local, local_to_global
from drift.data.scene import AGENT_TYPES, EGO_LENGTH, EGO_WIDTH, REAR_AXLE_TO_CENTER, Scene
from drift.data.show import COLORS, draw_map, plt
from drift.errors import DriftError
from drift.experiments.report.figures import DPI, PANEL_IN, save_png

STEP_S = 0.1  # drift-sim's step (episode.py: the tracker and SUMO at 10 Hz)
MOMENTS = 4  # panels per episode: takeover, two between (or the first infraction), the end
ROW_TITLE_IN = 0.45  # extra height per row for its two-line title
LEGEND_IN = 0.35  # extra height for the legend under the figure
MARGIN_M = 8.0  # the window keeps every path this far from its edge
MIN_SPAN_M = 40.0  # the window is at least this wide and tall (an ego that stops)
TRAIL_STEPS = (10, 5)  # the others' faded boxes 1 s and 0.5 s before the moment
# an .npz from before box_kind keeps no agent type: SUMO's default pedestrian is 0.215 m long,
# its bicycle 1.6 m (SUMO vType defaults), so there a box shorter than this is a pedestrian
PEDESTRIAN_MAX_LENGTH_M = 1.0
PEDESTRIAN = AGENT_TYPES.index("pedestrian")
PLAN_COLOR = "#9467bd"
INFRACTION_COLOR = "#ffbf00"
GIF_FPS = 4  # frames a second: one frame per decision, twice real time


@dataclass
class _Episode:
    token: str
    info: dict[str, Any]
    states: np.ndarray  # (T, 11) scorer states, row 0 the takeover
    plans: np.ndarray  # (D, 8, 3) each in the local frame of its decision's pose
    human: np.ndarray  # (T, 3) the logged ego's rear axle
    box_step: np.ndarray  # (N,)
    boxes: np.ndarray  # (N, 5) x, y, heading, length, width (box centre)
    scene: Scene
    box_kind: np.ndarray | None = None  # (N,) AGENT_TYPES index; None in an older .npz
    red_step: np.ndarray | None = None  # (M,) with red_lane: the red connectors per step
    red_lane: np.ndarray | None = None  # (M,) lane connector ids; None in an older .npz


def _episode_folder(episode_dir: str | Path) -> Path:
    """The folder of ``<token>.json`` files: ``episode_dir`` itself, or its ``episodes/``
    (drift-sim's OUT)."""
    folder = Path(episode_dir)
    return folder / EPISODES if (folder / EPISODES).is_dir() else folder


def _load(folder: Path, token: str, cache: SceneCache) -> _Episode:
    json_path, npz_path = folder / f"{token}.json", folder / f"{token}.npz"
    if not json_path.exists() or not npz_path.exists():
        raise DriftError(f"{folder}: no episode {token} (need {token}.json and {token}.npz)")
    with np.load(npz_path) as data:  # allow_pickle stays False: a file never runs code
        arrays = {k: np.asarray(data[k]) for k in ("states", "plans", "human", "box_step", "boxes")}
        for key in ("box_kind", "red_step", "red_lane"):  # episodes before these keys lack them
            if key in data:
                arrays[key] = np.asarray(data[key])
    return _Episode(token, json.loads(json_path.read_text()), scene=cache.scene(token), **arrays)


def _infraction(ep: _Episode) -> tuple[int, str] | None:
    """(step, kinds) of the episode's first infraction (metrics.py first_infraction_s)."""
    t = ep.info.get("first_infraction_s")
    if t is None:
        return None
    kinds = [k for k in INFRACTIONS if ep.info.get(f"first_{k}_s") == t and k != "ttc"]
    step = min(int(round(float(t) / STEP_S)), len(ep.states) - 1)
    return step, ", ".join(k.replace("_", " ") for k in kinds) or "infraction"


def _moments(ep: _Episode, count: int = MOMENTS) -> list[int]:
    """Evenly spaced steps from the takeover to the end; the interior one nearest the first
    infraction moved onto it."""
    last = len(ep.states) - 1
    steps = [int(round(s)) for s in np.linspace(0, last, count)]
    hit = _infraction(ep)
    if hit is not None and count > 2 and 0 < hit[0] < last:
        nearest = min(range(1, count - 1), key=lambda i: abs(steps[i] - hit[0]))
        steps[nearest] = hit[0]
    return sorted(set(steps))


def _every(ep: _Episode) -> int:
    """Steps between two decisions of the episode (an episode file before the key: 2 Hz)."""
    return decision_steps(ep.info.get("decision_hz", 2.0))


def _plans_global(ep: _Episode) -> list[np.ndarray]:
    """Each decision's plan in the global frame, its decision pose first (9, 3)."""
    out = []
    for d, plan in enumerate(ep.plans):
        step = d * _every(ep)
        if step >= len(ep.states):
            break
        pose = ep.states[step, :3]
        out.append(np.vstack([pose, local_to_global(plan, pose)]))
    return out


def _plot(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Global (…, ≥2) → plot coordinates (right, up) in the frame of ``origin``, heading up."""
    local = global_to_local(np.asarray(points, dtype=np.float64)[..., :2], origin)
    return np.stack([-local[..., 1], local[..., 0]], axis=-1)


def _window(ep: _Episode, plans: list[np.ndarray]) -> tuple[float, float, float, float]:
    """(x0, x1, y0, y1) in plot coordinates around the driven and logged paths and the plans."""
    origin = ep.states[0, :3]
    points = [ep.states[:, :2], ep.human[:, :2], *[p[:, :2] for p in plans]]
    xy = _plot(np.concatenate(points), origin)
    xy = xy[np.isfinite(xy).all(axis=1)]
    lo, hi = xy.min(axis=0) - MARGIN_M, xy.max(axis=0) + MARGIN_M
    centre, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, MIN_SPAN_M / 2)
    return centre[0] - half[0], centre[0] + half[0], centre[1] - half[1], centre[1] + half[1]


def _ego_box(pose: np.ndarray) -> np.ndarray:
    """(5,) the Pacifica footprint around a rear-axle pose."""
    x, y, h = (float(v) for v in pose[:3])
    c = REAR_AXLE_TO_CENTER
    return np.array([x + c * math.cos(h), y + c * math.sin(h), h, EGO_LENGTH, EGO_WIDTH])


def _patches(ax: Any, boxes: np.ndarray, origin: np.ndarray, **style: Any) -> list[Any]:
    from matplotlib.collections import PolyCollection

    if not len(boxes):
        return []
    return [ax.add_collection(PolyCollection(list(_plot(box_corners(boxes), origin)), **style))]


def _draw_static(ax: Any, ep: _Episode, layers: Any, window: tuple, lights: bool) -> None:
    """What does not change over the episode: the map, the logged human's path, the window."""
    x0, x1, y0, y1 = window
    origin = ep.states[0, :3]
    centre = local_to_global(np.array([[(y0 + y1) / 2, -(x0 + x1) / 2]]), origin)[0]
    radius = max(x1 - x0, y1 - y0)  # the panel's shape may widen the window up to this
    draw_map(ax, ep.scene, layers.patch(centre, radius), origin, lights=lights)
    human = _plot(ep.human, origin)
    ax.plot(human[:, 0], human[:, 1], color=COLORS["human"], lw=1.3, ls="--", zorder=10,
            label="logged human")  # fmt: skip
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)  # the aspect stays "auto": _fill gives the limits the box's shape
    ax.set_facecolor("#eef2ea")
    ax.set_xticks([])
    ax.set_yticks([])


def _fill(fig: Any, axes: list[Any]) -> None:
    """Grow each panel's window about its centre (never shrink it) to the shape of its layout
    box: metres equal on both axes and the map filling the panel (as figures.py
    _fill_panels)."""
    fig.draw_without_rendering()  # runs the constrained layout
    for ax in axes:
        box = ax.get_window_extent()
        ratio = box.width / max(box.height, 1e-9)
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        if (x1 - x0) / (y1 - y0) < ratio:
            half, mid = (y1 - y0) * ratio / 2, (x0 + x1) / 2
            ax.set_xlim(mid - half, mid + half)
        else:
            half, mid = (x1 - x0) / ratio / 2, (y0 + y1) / 2
            ax.set_ylim(mid - half, mid + half)


def _red_lights(ax: Any, ep: _Episode, layers: Any, step: int, window: tuple) -> list[Any]:
    """The lane connectors red at ``step`` near the window (as draw_map draws those of t = 0)."""
    if ep.red_step is None or ep.red_lane is None:
        return []
    origin = ep.states[0, :3]
    x0, x1, y0, y1 = window
    centre, reach = np.array([(x0 + x1) / 2, (y0 + y1) / 2]), max(x1 - x0, y1 - y0)
    made: list[Any] = []
    for lane in ep.red_lane[ep.red_step == step]:
        if str(lane) in layers.lanes:
            line = _plot(layers.lanes[str(lane)].centerline, origin)
            if np.abs(line - centre).max(axis=1).min() > reach:
                continue
            made += ax.plot(line[:, 0], line[:, 1], color=COLORS["red"], lw=1.0, alpha=0.75,
                            zorder=5, label="red lane connector (now)")  # fmt: skip
    return made


def _walkers(ep: _Episode, rows: np.ndarray) -> np.ndarray:
    """(k,) bool: which of the boxes ``ep.boxes[rows]`` are pedestrians."""
    if ep.box_kind is not None:
        return ep.box_kind[rows] == PEDESTRIAN
    return ep.boxes[rows, 3] < PEDESTRIAN_MAX_LENGTH_M


def _draw_moment(ax: Any, ep: _Episode, plans: list[np.ndarray], step: int, window: tuple,
                 layers: Any) -> list[Any]:  # fmt: skip
    """The moment ``step``: driven path, plans so far, boxes, red lights, infraction; the
    artists drawn."""
    origin = ep.states[0, :3]
    x0, x1, y0, y1 = window
    reach = max(x1 - x0, y1 - y0)
    made: list[Any] = _red_lights(ax, ep, layers, step, window)
    driven = _plot(ep.states[:, :2], origin)
    made += ax.plot(driven[step:, 0], driven[step:, 1], color=COLORS["ego"], lw=1.0, alpha=0.3,
                    zorder=11)  # fmt: skip
    made += ax.plot(driven[: step + 1, 0], driven[: step + 1, 1], color=COLORS["ego"], lw=1.8,
                    zorder=12, label="driven")  # fmt: skip
    current = min(step // _every(ep), len(plans) - 1)
    for d in range(current + 1):
        bold = d == current
        if not bold and d * _every(ep) % DECISION_STEPS:  # earlier plans: those of each 0.5 s
            continue
        line = _plot(plans[d], origin)
        made += ax.plot(line[:, 0], line[:, 1], color=PLAN_COLOR, lw=1.4 if bold else 0.6,
                        alpha=1.0 if bold else 0.45, marker="o" if bold else None, ms=2,
                        zorder=13 if bold else 11.5,
                        label="plan (now; earlier thin)" if bold else None)  # fmt: skip
    for back, alpha in zip((*TRAIL_STEPS, 0), (0.12, 0.25, 1.0), strict=True):
        idx = np.flatnonzero(ep.box_step == step - back) if step - back >= 0 else np.zeros(0, int)
        near = np.abs(_plot(ep.boxes[idx, :2], origin) - [(x0 + x1) / 2, (y0 + y1) / 2])
        idx = idx[near.max(axis=1) < reach]
        at, walker = ep.boxes[idx], _walkers(ep, idx)
        edge = "black" if back == 0 else "none"
        for kind, rows in (("vehicle", at[~walker]), ("pedestrian", at[walker])):
            made += _patches(ax, rows, origin, facecolor=COLORS[kind], edgecolor=edge, lw=0.4,
                             alpha=alpha, zorder=8)  # fmt: skip
    human_step = min(step, len(ep.human) - 1)
    made += _patches(ax, _ego_box(ep.human[human_step])[None], origin, facecolor="none",
                     edgecolor=COLORS["human"], lw=1.0, zorder=14)  # fmt: skip
    made += _patches(ax, _ego_box(ep.states[step])[None], origin, facecolor=COLORS["ego"],
                     edgecolor="black", lw=0.6, zorder=15)  # fmt: skip
    hit = _infraction(ep)
    if hit is not None and hit[0] <= step:
        at = driven[hit[0]]
        made += ax.plot(at[0], at[1], marker="*", ms=13, color=INFRACTION_COLOR, mec="black",
                        mew=0.7, ls="none", zorder=16, label="first infraction")  # fmt: skip
    return made


def _box_handles() -> dict[str, Any]:
    """Legend entries of the boxes (collections carry no legend label)."""
    from matplotlib.patches import Patch

    return {
        "ego": Patch(facecolor=COLORS["ego"], edgecolor="black", lw=0.6),
        "logged human's box": Patch(facecolor="none", edgecolor=COLORS["human"], lw=1.0),
        "vehicle (faded: 0.5 s, 1 s before)": Patch(facecolor=COLORS["vehicle"],
                                                     edgecolor="black", lw=0.4),
        "pedestrian": Patch(facecolor=COLORS["pedestrian"], edgecolor="black", lw=0.4),
    }  # fmt: skip


def _summary(ep: _Episode) -> list[str]:
    """The episode's title parts: who drove how long; score and end; progress; infraction."""
    i = ep.info
    hit = _infraction(ep)
    duration = i.get("duration_s", STEP_S * (len(ep.states) - 1))
    return [
        f"{ep.token}  {planner_label(i.get('planner', '?'))} ({i.get('mode', '?')}), "
        f"{duration:.1f} s",
        f"score {i.get('score', math.nan):.3f}, end: {i.get('end_reason', '?')}",
        f"progress {i.get('ego_progress_m', math.nan):.0f} m "
        f"({i.get('progress_ratio', math.nan):.0%} of the human's)",
        f"first infraction: {hit[1]} at {i['first_infraction_s']:.1f} s" if hit
        else "no infraction",
    ]  # fmt: skip


def _panel_title(ep: _Episode, step: int) -> str:
    hit = _infraction(ep)
    note = "  (first infraction)" if hit is not None and hit[0] == step else ""
    return f"t = {step * STEP_S:.1f} s{note}"


def episode_figure(scenes_dir: str | Path, episode_dir: str | Path, tokens: list[str],
                   out_png: str | Path, title: str | None = None) -> Path:  # fmt: skip
    """One row per episode of ``tokens``: a strip of MOMENTS BEV panels over time (module
    docstring), the metrics in the row's title, one legend under the figure. ``episode_dir``:
    drift-sim's OUT or its ``episodes/``. Returns the PNG path (fixed size: rows × PANEL_IN)."""
    tokens = [str(t) for t in tokens]
    if not tokens:
        raise DriftError("episode_figure: no episodes to draw")
    cache = SceneCache(scenes_dir)
    folder = _episode_folder(episode_dir)
    episodes = [_load(folder, t, cache) for t in tokens]
    width = MOMENTS * PANEL_IN[0]
    height = len(episodes) * (PANEL_IN[1] + ROW_TITLE_IN) + LEGEND_IN + (0.4 if title else 0)
    fig = plt.figure(figsize=(width, height), dpi=DPI, layout="constrained")
    rows = fig.subfigures(len(episodes), 1, squeeze=False)[:, 0]
    for row, ep in zip(rows, episodes, strict=True):
        layers = cache.map(ep.scene.map_name)
        plans = _plans_global(ep)
        window = _window(ep, plans)
        steps = _moments(ep)
        axes = row.subplots(1, MOMENTS, squeeze=False)[0]
        for ax, step in zip(axes, steps, strict=False):
            # an older .npz has no lights per step: the scene's lights of t = 0 instead
            _draw_static(ax, ep, layers, window, lights=step == 0 and ep.red_step is None)
            if plans:
                _draw_moment(ax, ep, plans, step, window, layers)
            ax.set_title(_panel_title(ep, step), fontsize=8)
        for ax in axes[len(steps) :]:
            ax.axis("off")
        parts = _summary(ep)
        row.suptitle(parts[0] + "\n" + ", ".join(parts[1:]), fontsize=8.5)
    handles: dict[str, Any] = {}
    for ax in fig.axes:
        for h, label in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(label, h)
    handles.update(_box_handles())
    fig.legend(list(handles.values()), list(handles), loc="outside lower center",
               ncol=min(len(handles), 5), fontsize=7, framealpha=0.85)  # fmt: skip
    if title:
        fig.suptitle(title, fontsize=11)
    _fill(fig, [ax for ax in fig.axes if ax.axison])  # last: after the titles and the legend
    return save_png(fig, out_png)


def pick_episodes(episode_dir: str | Path, n: int = 3) -> list[str]:
    """``n`` episodes spread over the score ranking, worst first: n = 3 gives the worst, the
    median and the best. Ties sort by the earlier first infraction, then the token, so the same
    folder always gives the same list."""
    if n <= 0:
        return []
    folder = _episode_folder(episode_dir)
    rows = [json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))]
    if not rows:
        raise DriftError(f"{episode_dir}: no episode files (<token>.json); run drift-sim first")
    ranked = sorted(rows, key=lambda r: (float(r.get("score") or 0.0),
                                         r.get("first_infraction_s") or math.inf, r["token"]))  # fmt: skip
    picks = [int(round(i)) for i in np.linspace(0, len(ranked) - 1, min(n, len(ranked)))]
    return [ranked[i]["token"] for i in dict.fromkeys(picks)]


def episode_gif(scenes_dir: str | Path, episode_dir: str | Path, token: str,
                out_gif: str | Path, fps: int = GIF_FPS) -> Path:  # fmt: skip
    """One episode animated, a frame per decision (0.5 s) and the last step, one PANEL_IN panel
    as :func:`episode_figure` draws it (the red lights of each moment; an older .npz without
    them: none). Needs Pillow."""
    try:
        from PIL import Image
    except ImportError:
        raise DriftError("episode_gif: Pillow is not installed (a matplotlib dependency)") from None

    cache = SceneCache(scenes_dir)
    ep = _load(_episode_folder(episode_dir), str(token), cache)
    plans = _plans_global(ep)
    if not plans:
        raise DriftError(f"{token}: the episode has no decision to animate")
    window = _window(ep, plans)
    fig, ax = plt.subplots(figsize=PANEL_IN, dpi=DPI, layout="constrained")
    layers = cache.map(ep.scene.map_name)
    _draw_static(ax, ep, layers, window, lights=False)
    fig.suptitle("\n".join(_summary(ep)), fontsize=7)
    _fill(fig, [ax])
    last = len(ep.states) - 1
    frames = []
    for step in sorted({*range(0, last + 1, DECISION_STEPS), last}):
        made = _draw_moment(ax, ep, plans, step, window, layers)
        ax.set_title(_panel_title(ep, step), fontsize=8)
        fig.canvas.draw()
        frames.append(Image.fromarray(np.asarray(fig.canvas.buffer_rgba())).convert("RGB"))
        for artist in made:
            artist.remove()
    out = Path(out_gif)
    # Pillow itself, as matplotlib's PillowWriter does, but into a file object: atomic
    with atomic_open(out) as handle:
        frames[0].save(handle, format="GIF", save_all=True, append_images=frames[1:],
                       duration=int(1000 / fps), loop=0)  # fmt: skip
    plt.close(fig)
    return out
