"""The report's figures: each writes a readable PNG of the expected size (fast, tiny cache)."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from drift.data.cache import SceneCache
from drift.data.predictions import save_predictions
from drift.errors import DriftError
from drift.experiments.report import figures
from drift.experiments.report.figures import curve_figure, pick_scenes, proposals_figure

ALPHA = np.array([0.5] * 32 + [0.9] * 16, dtype=np.float32)


def _predictions(
    cache: SceneCache, path: Path, proposals: bool = True, alpha: np.ndarray = ALPHA
) -> Path:
    """Plan = expert + small offsets; proposals = expert + random offsets growing with time."""
    rng = np.random.default_rng(0)
    tokens = cache.tokens
    expert = np.stack([cache.scene(t).human_trajectory() for t in tokens])
    poses = expert + rng.normal(0.0, 0.3, expert.shape).astype(np.float32)
    extra = {}
    if proposals:
        k = len(alpha)
        ramp = np.linspace(0.1, 1.0, 8)[None, None, :, None]
        scale = rng.uniform(0.2, 3.0, (len(tokens), 1, 1, 1))
        noise = rng.normal(0.0, 1.0, (len(tokens), k, 8, 2)) * ramp * scale
        extra = {
            "proposals": (expert[:, None, :, :2] + noise).astype(np.float32),
            "proposal_alpha": alpha,
        }
    save_predictions(path, tokens, poses, **extra)
    return path


def _png_shape(path: Path) -> tuple[int, int]:
    assert path.exists() and path.stat().st_size > 0
    image = mpimg.imread(path)
    assert image.ndim == 3 and image.shape[2] in (3, 4)
    return image.shape[0], image.shape[1]  # height, width in pixels


def _px(inches: float) -> int:
    return int(round(inches * figures.DPI))


def test_proposals_figure_two_alpha_groups(tiny_cache: SceneCache, tmp_path: Path) -> None:
    preds = _predictions(tiny_cache, tmp_path / "pred.npz")
    tokens = tiny_cache.tokens[:4]
    out = proposals_figure(tiny_cache.root, preds, tokens, tmp_path / "fig3.png", title="test")
    assert out == tmp_path / "fig3.png"
    h, w = _png_shape(out)
    assert w == _px(4 * figures.PANEL_IN[0])  # four panels in one row, no colorbar
    assert h == _px(figures.PANEL_IN[1] + figures.PANEL_TITLE_IN)


def test_proposals_figure_colorbar_and_two_rows(tiny_cache: SceneCache, tmp_path: Path) -> None:
    alpha = np.linspace(0.3, 0.95, 12).astype(np.float32)  # > 4 distinct α: colormap + colorbar
    preds = _predictions(tiny_cache, tmp_path / "pred.npz", alpha=alpha)
    tokens = tiny_cache.tokens[:6]
    out = proposals_figure(tiny_cache.root, preds, tokens, tmp_path / "f.png", ncols=3)
    h, w = _png_shape(out)
    assert w == _px(3 * figures.PANEL_IN[0] + figures.COLORBAR_IN)
    assert h == _px(2 * figures.PANEL_IN[1])


def test_proposals_figure_without_proposals(tiny_cache: SceneCache, tmp_path: Path) -> None:
    preds = _predictions(tiny_cache, tmp_path / "plan_only.npz", proposals=False)
    out = proposals_figure(tiny_cache.root, preds, tiny_cache.tokens[:3], tmp_path / "p.png")
    h, w = _png_shape(out)
    assert (h, w) == (_px(figures.PANEL_IN[1]), _px(3 * figures.PANEL_IN[0]))


def test_proposals_figure_without_alpha(tiny_cache: SceneCache, tmp_path: Path) -> None:
    """Proposals but no proposal_alpha: drawn in one neutral colour."""
    full = _predictions(tiny_cache, tmp_path / "pred.npz")
    with np.load(full) as data:
        arrays = {k: data[k] for k in data.files if k != "proposal_alpha"}
    tokens, poses = list(arrays.pop("tokens")), arrays.pop("poses")
    save_predictions(tmp_path / "no_alpha.npz", tokens, poses, **arrays)
    out = proposals_figure(
        tiny_cache.root, tmp_path / "no_alpha.npz", tokens[:1], tmp_path / "a.png"
    )
    assert _png_shape(out) == (_px(figures.PANEL_IN[1]), _px(figures.PANEL_IN[0]))


def test_proposals_figure_unknown_token(tiny_cache: SceneCache, tmp_path: Path) -> None:
    preds = _predictions(tiny_cache, tmp_path / "pred.npz", proposals=False)
    with pytest.raises(DriftError, match="no prediction for token"):
        proposals_figure(tiny_cache.root, preds, ["0" * 16], tmp_path / "x.png")


def test_pick_scenes_deterministic(tiny_cache: SceneCache, tmp_path: Path) -> None:
    preds = _predictions(tiny_cache, tmp_path / "pred.npz")
    first = pick_scenes(tiny_cache.root, preds, n=4, seed=0)
    assert first == pick_scenes(tiny_cache.root, preds, n=4, seed=0)
    assert len(first) == 4 and len(set(first)) == 4
    assert all(t in tiny_cache for t in first)
    commands = {tiny_cache.scene(t).command for t in tiny_cache.tokens}
    picked = [tiny_cache.scene(t).command for t in first]
    for command in {"left", "straight", "right"} & commands:  # one per command in the cache
        assert command in picked
    # without proposals: still deterministic, still cache tokens
    plan_only = _predictions(tiny_cache, tmp_path / "plan_only.npz", proposals=False)
    again = pick_scenes(tiny_cache.root, plan_only, n=3, seed=1)
    assert again == pick_scenes(tiny_cache.root, plan_only, n=3, seed=1)
    assert len(again) == 3 and all(t in tiny_cache for t in again)
    assert len(pick_scenes(tiny_cache.root, preds, n=100)) == len(tiny_cache)


def test_curve_figure_categorical(tmp_path: Path) -> None:
    rows = [
        {"mix": "0.5:32+0.9:16", "pdms": 0.84, "ci_low": 0.82, "ci_high": 0.86, "series": "full"},
        {"mix": "0.5:48", "pdms": 0.83, "ci_low": 0.80, "ci_high": 0.85, "series": "full"},
        {"mix": "0.9:48", "pdms": 0.82, "ci_low": math.nan, "ci_high": math.nan, "series": "full"},
        {"mix": "0.5:48", "pdms": 0.80, "ci_low": 0.78, "ci_high": 0.83, "series": "mean agg"},
    ]
    out = curve_figure(rows, "mix", tmp_path / "mix.png", "α mix", "PDMS vs α", categorical=True)
    h, w = _png_shape(out)
    assert (h, w) == (_px(figures.CURVE_IN[1]), _px(figures.CURVE_IN[0]))


def test_curve_figure_numeric_log2(tmp_path: Path) -> None:
    rows = [
        {"K": k, "pdms": 0.7 + 0.02 * i, "ci_low": 0.68 + 0.02 * i, "ci_high": 0.72 + 0.02 * i}
        for i, k in enumerate([1, 4, 16, 48, 64])
    ]
    rows.append({"K": 8, "pdms": 0.75, "ci_low": None, "ci_high": None})  # no interval
    out = curve_figure(rows, "K", tmp_path / "k.png", "proposal count K", "PDMS vs K")
    assert _png_shape(out) == (_px(figures.CURVE_IN[1]), _px(figures.CURVE_IN[0]))
    narrow = [{"K": k, "pdms": 0.8, "ci_low": 0.79, "ci_high": 0.81} for k in (16, 32, 48)]
    assert _png_shape(curve_figure(narrow, "K", tmp_path / "n.png", "K", "linear"))[1] > 0
    with pytest.raises(DriftError):
        curve_figure([], "K", tmp_path / "e.png", "K", "empty")


def _drawn(monkeypatch: pytest.MonkeyPatch) -> list:
    """The figures proposals_figure saves (their axes hold what was drawn)."""
    saved = []
    save = figures.save_png

    def keep(fig, out):  # noqa: ANN001, ANN202
        saved.append(fig)
        return save(fig, out)

    monkeypatch.setattr(figures, "save_png", keep)
    return saved


def test_proposals_figure_draws_plan_expert_and_each_alpha_group(
    tiny_cache: SceneCache, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """What each panel draws, not only the PNG's size: the final plan where the file puts it
    (BEV: x right = -y, up = forward), every proposal in its α group's colour, the legend."""
    from matplotlib.colors import to_rgba

    saved = _drawn(monkeypatch)
    preds = _predictions(tiny_cache, tmp_path / "pred.npz")
    tokens = tiny_cache.tokens[:2]
    proposals_figure(tiny_cache.root, preds, tokens, tmp_path / "fig3.png")
    with np.load(preds) as data:
        rows = {str(t): i for i, t in enumerate(data["tokens"])}
        poses, props = data["poses"], data["proposals"]
    axes = saved[0].axes
    for ax, token in zip(axes, tokens, strict=True):
        lines = {id(line): line for line in ax.get_lines()}.values()
        plan = poses[rows[token]]
        plan_lines = [ln for ln in lines if ln.get_label() == "final plan"]
        assert len(plan_lines) == 1
        np.testing.assert_allclose(plan_lines[0].get_xdata(), -plan[:, 1], atol=1e-5)
        np.testing.assert_allclose(plan_lines[0].get_ydata(), plan[:, 0], atol=1e-5)
        assert to_rgba(plan_lines[0].get_color()) == to_rgba(figures.PLAN_COLOR)
        for g, (value, count) in enumerate([(0.5, 32), (0.9, 16)]):
            color = to_rgba(figures.ALPHA_GROUP_COLORS[g])
            group = [ln for ln in lines if to_rgba(ln.get_color())[:3] == color[:3]
                     and len(ln.get_xdata()) == 8]  # fmt: skip
            assert len(group) == count, (value, len(group))
            chosen = props[rows[token]][ALPHA == value]
            drawn = np.array(sorted(tuple(ln.get_ydata()) for ln in group))
            expected = np.array(sorted(tuple(p[:, 0].astype(np.float64)) for p in chosen))
            np.testing.assert_allclose(drawn, expected, atol=1e-4)
        assert "proposals" in ax.get_title() and token in ax.get_title()
    labels = [t.get_text() for t in axes[0].get_legend().get_texts()]
    assert "final plan" in labels and "proposals α = 0.5 (32)" in labels
    assert "proposals α = 0.9 (16)" in labels and axes[1].get_legend() is None


def test_proposals_figure_plan_only_draws_no_proposals(
    tiny_cache: SceneCache, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    saved = _drawn(monkeypatch)
    preds = _predictions(tiny_cache, tmp_path / "plan_only.npz", proposals=False)
    proposals_figure(tiny_cache.root, preds, tiny_cache.tokens[:1], tmp_path / "p.png")
    ax = saved[0].axes[0]
    assert "no proposals" in ax.get_title()
    assert not any(ln.get_label().startswith("proposals") for ln in ax.get_lines())
