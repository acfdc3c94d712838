"""`drift-data show`: a BEV map of one scene beside its 4 camera frames, as a PNG; with
``--bev`` also the raster the ``bev`` encoder reads (drift/data/bev.py), one panel per channel."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon as PolygonPatch  # noqa: E402

from drift.data.atomic import atomic_write_with  # noqa: E402
from drift.data.bev import BEV_CHANNELS, BevSpec, rasterize  # noqa: E402
from drift.data.cache import SceneCache  # noqa: E402
from drift.data.geometry import box_corners, global_to_local  # noqa: E402
from drift.data.map import (  # noqa: E402
    CROSSWALK,
    INTERSECTION,
    LANE,
    LANE_CONNECTOR,
    ROADBLOCK,
    WALKWAY,
    MapLayers,
)
from drift.data.scene import (  # noqa: E402
    CURRENT_FRAME,
    CURRENT_STATE,
    EGO_FRONT_LENGTH,
    EGO_REAR_LENGTH,
    EGO_WIDTH,
    FRAME_INTERVAL_S,
    NUM_HISTORY_FRAMES,
    TL_RED,
    TL_YELLOW,
    Scene,
)
from drift.errors import CacheError, DriftError  # noqa: E402

VIEW_M = (-30.0, 70.0, -40.0, 40.0)  # x back, x ahead, y right, y left of the BEV window
COLORS = {
    "road": "#c9cdd2",
    "walk": "#e8e4dc",
    "lane_edge": "#9aa1a9",
    "route": "#9cc3ff",
    "centerline": "#1f5fbf",
    "ego": "#d62728",
    "human": "#2ca02c",
    "vehicle": "#4c4c4c",
    "pedestrian": "#8c564b",
    "red": "#e41a1c",
    "yellow": "#ffbf00",
}


def _xy(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Local (x forward, y left) → plot coordinates (right, up) with the ego heading up."""
    local = global_to_local(np.asarray(points)[:, :2], origin)
    return np.column_stack([-local[:, 1], local[:, 0]])


def _poly(ax, points, origin, **style) -> None:  # noqa: ANN001
    ax.add_patch(PolygonPatch(_xy(points, origin), closed=True, **style))


def draw_bev(ax, cache: SceneCache, token: str) -> None:  # noqa: ANN001
    """One scene's BEV in the ego frame (x forward drawn up): its map patch, the agents of the
    history frames, the ego with its past and the human's 4 s future."""
    scene = cache.scene(token)
    origin = scene.ego_pose
    draw_map(ax, scene, cache.map_patch(scene), origin)
    _draw_agents(ax, scene, origin)
    _draw_ego(ax, scene)
    x0, x1, y0, y1 = VIEW_M
    ax.set_xlim(-y1, -y0)
    ax.set_ylim(x0, x1)
    ax.set_aspect("equal")
    ax.set_facecolor("#eef2ea")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.legend(loc="lower left", fontsize=7, framealpha=0.8)


def draw_map(  # noqa: ANN001 (ax: a matplotlib Axes)
    ax, scene: Scene, patch: MapLayers, origin: np.ndarray, lights: bool = True
) -> None:
    """``patch`` in the frame of ``origin`` (x forward drawn up): walkways, road, intersections,
    crosswalks, lanes, ``scene``'s route lanes and centerline and, with ``lights``, its red and
    yellow lane connectors at t = 0 (the closed-loop figures draw later moments without them)."""
    for area in patch.areas.values():
        if area.layer == WALKWAY:
            _poly(ax, area.polygon, origin, facecolor=COLORS["walk"], edgecolor="none", zorder=1)
    for rb in patch.roadblocks.values():
        if rb.layer == ROADBLOCK:
            _poly(ax, rb.polygon, origin, facecolor=COLORS["road"], edgecolor="none", zorder=2)
    for area in patch.areas.values():
        if area.layer == INTERSECTION:
            _poly(
                ax,
                area.polygon,
                origin,
                facecolor=COLORS["road"],
                edgecolor="#b0b5bb",
                lw=0.4,
                zorder=2,
            )
        elif area.layer == CROSSWALK:
            _poly(
                ax, area.polygon, origin, facecolor="white", edgecolor="none", alpha=0.8, zorder=3
            )
    route = set(scene.route_lane_ids)
    for lane in patch.lanes.values():
        if lane.id in route and lane.layer == LANE:
            _poly(
                ax,
                lane.polygon,
                origin,
                facecolor=COLORS["route"],
                edgecolor="none",
                alpha=0.45,
                zorder=3,
            )
        if lane.layer == LANE:
            _poly(
                ax,
                lane.polygon,
                origin,
                fill=False,
                edgecolor=COLORS["lane_edge"],
                lw=0.4,
                zorder=4,
            )
        line = _xy(lane.centerline, origin)
        style = (
            dict(lw=0.3, color="#ffffff", zorder=4)
            if lane.layer == LANE_CONNECTOR
            else dict(lw=0.4, color="#f4f4f4", ls=(0, (4, 4)), zorder=4)
        )
        ax.plot(line[:, 0], line[:, 1], **style)
    # red / yellow lane connectors at t = 0
    for cid, state in zip(scene.tl_connector_ids, scene.tl_state[CURRENT_STATE], strict=True):
        if lights and state in (TL_RED, TL_YELLOW) and cid in patch.lanes:
            line = _xy(patch.lanes[cid].centerline, origin)
            color = COLORS["red"] if state == TL_RED else COLORS["yellow"]
            ax.plot(line[:, 0], line[:, 1], color=color, lw=1.0, alpha=0.75, zorder=5)
    if lights:
        ax.plot([], [], color=COLORS["red"], lw=1.0, label="red lane connector")
    centerline = _xy(scene.route_centerline, origin)
    ax.plot(
        centerline[:, 0],
        centerline[:, 1],
        color=COLORS["centerline"],
        lw=1.2,
        zorder=6,
        label="route centerline",
    )


def _draw_agents(ax, scene: Scene, origin: np.ndarray) -> None:  # noqa: ANN001
    # agents: past frames faded, current frame solid, with a heading tick
    for f in range(NUM_HISTORY_FRAMES):
        boxes, velocity, types, _ = scene.agents_at(f)
        alpha = 0.15 + 0.85 * (f == CURRENT_FRAME)
        for box, kind in zip(boxes, types, strict=True):
            color = COLORS["pedestrian"] if kind == 1 else COLORS["vehicle"]
            corners = box_corners(box[None])[0]
            _poly(
                ax,
                corners,
                origin,
                facecolor=color,
                edgecolor="black" if f == CURRENT_FRAME else "none",
                lw=0.4,
                alpha=alpha,
                zorder=7,
            )
            if f == CURRENT_FRAME and kind != 1:
                nose = _xy(np.array([box[:2], (corners[0] + corners[1]) / 2]), origin)
                ax.plot(nose[:, 0], nose[:, 1], color="white", lw=0.8, zorder=8)


def _draw_ego(ax, scene: Scene) -> None:  # noqa: ANN001
    # ego (Pacifica footprint around the rear axle) and its past / future
    ego = np.array(
        [
            [
                (EGO_FRONT_LENGTH - EGO_REAR_LENGTH) / 2,
                0.0,
                0.0,
                EGO_FRONT_LENGTH + EGO_REAR_LENGTH,
                EGO_WIDTH,
            ]
        ]
    )
    corners = box_corners(ego)[0]
    ax.add_patch(
        PolygonPatch(
            np.column_stack([-corners[:, 1], corners[:, 0]]),
            facecolor=COLORS["ego"],
            edgecolor="black",
            lw=0.6,
            zorder=9,
        )
    )
    past = scene.past_trajectory()
    ax.plot(-past[:, 1], past[:, 0], color=COLORS["ego"], lw=1.0, alpha=0.6, zorder=9)
    human = scene.human_trajectory()
    ax.plot(
        -human[:, 1],
        human[:, 0],
        color=COLORS["human"],
        lw=1.6,
        ls="--",
        marker="o",
        ms=2.5,
        zorder=10,
        label="human 4 s",
    )


# the figure formats ``drift-data show --out`` writes, by file extension (matplotlib's writers;
# JPEG goes through Pillow, a matplotlib dependency)
FIGURE_FORMATS = {".png": "png", ".jpg": "jpeg", ".jpeg": "jpeg", ".pdf": "pdf", ".svg": "svg"}


def figure_format(out: str | Path) -> str:
    """matplotlib's format name for ``out``'s extension; a one-line error for any other."""
    suffix = Path(out).suffix.lower()
    if suffix not in FIGURE_FORMATS:
        raise DriftError(
            f"--out {out}: unknown figure extension {suffix or '(none)'!r}; "
            f"use one of {', '.join(FIGURE_FORMATS)}"
        )
    return FIGURE_FORMATS[suffix]


def show_scene(path: str | Path, token: str | None, out: str | Path) -> str:
    """Write the BEV map beside the 4 camera frames of one scene to ``out`` (PNG, JPEG, PDF or
    SVG by its extension); returns the path written."""
    fmt = figure_format(out)  # before any work: a wrong extension is refused, nothing written
    cache = SceneCache(path)
    token = _scene_token(cache, path, token)
    scene = cache.scene(token)
    frames = np.asarray(cache.images(token))
    fig = plt.figure(figsize=(13, 6.2), dpi=130)
    grid = fig.add_gridspec(2, 3, width_ratios=[1.25, 1, 1], wspace=0.04, hspace=0.12)
    draw_bev(fig.add_subplot(grid[:, 0]), cache, token)
    for f in range(NUM_HISTORY_FRAMES):
        ax = fig.add_subplot(grid[f // 2, 1 + f % 2])
        ax.imshow(frames[f], interpolation="bilinear")
        ax.set_title(f"CAM_F0  t = {(f - CURRENT_FRAME) * FRAME_INTERVAL_S:+.1f} s", fontsize=9)
        ax.axis("off")
    fig.suptitle(
        f"{scene.token}  {scene.map_name} ({scene.split})  command: {scene.command}  "
        f"speed {scene.ego_speed:.1f} m/s  agents {len(scene.agent_tokens)}",
        fontsize=11,
    )
    return _save(fig, out, fmt)


def _scene_token(cache: SceneCache, path: str | Path, token: str | None) -> str:
    """``token``, or the cache's first scene; a one-line error for an empty cache or a token
    it does not hold."""
    if not len(cache):
        raise CacheError(f"{path}: empty cache")
    token = token or cache.tokens[0]
    if token not in cache:
        raise CacheError(
            f"{path}: no scene with token {token!r}; `drift-data info {path}` lists the cache"
        )
    return token


def _save(fig, out: str | Path, fmt: str) -> str:  # noqa: ANN001
    """Write ``fig`` atomically in ``fmt``, close it; returns the path written."""
    out = Path(out)
    atomic_write_with(out, lambda handle: fig.savefig(handle, format=fmt, bbox_inches="tight"))
    plt.close(fig)
    return str(out)


def show_bev_raster(
    path: str | Path, token: str | None, out: str | Path, spec: BevSpec | None = None
) -> str:
    """Write the ``bev`` encoder's input raster of one scene (``spec``: a drift.data.bev.BevSpec,
    default the encoder's default) to ``out``: one panel per channel, forward up, left left,
    the rear axle marked; returns the path written."""
    fmt = figure_format(out)
    spec = spec or BevSpec()
    cache = SceneCache(path)
    scene = cache.scene(_scene_token(cache, path, token))
    raster = rasterize(scene, cache.map(scene.map_name), spec)  # (C, H, W) 0/1
    columns = 5
    rows = -(-len(BEV_CHANNELS) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(2.4 * columns, 2.6 * rows), dpi=110)
    extent = (spec.lateral_m, -spec.lateral_m, -spec.behind_m, spec.ahead_m)  # y left → right
    for ax, name, layer in zip(axes.flat, BEV_CHANNELS, raster, strict=False):
        ax.imshow(layer, cmap="gray_r", vmin=0, vmax=1, extent=extent, interpolation="nearest")
        ax.plot(0.0, 0.0, marker="^", color=COLORS["ego"], ms=5)
        ax.set_title(f"{name} ({int(layer.sum())} px)", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    for ax in list(axes.flat)[len(BEV_CHANNELS) :]:
        ax.axis("off")
    row_m, col_m = spec.metres_per_pixel
    fig.suptitle(
        f"{scene.token}: bev encoder input {spec.height}×{spec.width} px, {row_m:g} × {col_m:g} m "
        f"per px, {spec.ahead_m:g} m ahead, {spec.behind_m:g} m behind, ±{spec.lateral_m:g} m",
        fontsize=9,
    )
    return _save(fig, out, fmt)
