"""Closed-loop episode figures (issue 18 item 4): drift-sim's episode files drawn as BEV strips.

Two constant-velocity episodes of 3 s on drt_cache, then: the picks are the worst and the best
score, the figure is a PNG of its fixed size (rows × PANEL_IN at DPI), drawing again gives the
same bytes, the strip's moments include the first infraction, a missing episode is one line.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from drift.closed_loop.figures import (
    LEGEND_IN,
    MOMENTS,
    ROW_TITLE_IN,
    _moments,
    episode_figure,
    pick_episodes,
)
from drift.data.cache import SceneCache
from drift.errors import DriftError
from drift.experiments.report.figures import DPI, PANEL_IN


@pytest.fixture(scope="module")
def episodes(drt_cache: SceneCache, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from drift.closed_loop.run import run_closed_loop

    out = tmp_path_factory.mktemp("cl_figures")
    run_closed_loop(drt_cache.root, "constant_velocity", out, seconds=3.0, limit=2,
                    progress=False)  # fmt: skip
    return out


def test_figure_is_a_fixed_size_png_drawn_the_same_twice(
    drt_cache: SceneCache, episodes: Path, tmp_path: Path
) -> None:
    tokens = pick_episodes(episodes, 3)  # only 2 episodes: each once
    scores = {t: json.loads((episodes / "episodes" / f"{t}.json").read_text())["score"]
              for t in drt_cache.tokens[:2]}  # fmt: skip
    assert sorted(tokens) == sorted(scores) and len(tokens) == 2
    assert scores[tokens[0]] <= scores[tokens[1]]  # worst first
    first = episode_figure(drt_cache.root, episodes, tokens, tmp_path / "a.png", title="cv")
    again = episode_figure(drt_cache.root, episodes / "episodes", tokens, tmp_path / "b.png",
                           title="cv")  # fmt: skip
    assert first.read_bytes() == again.read_bytes()
    with Image.open(first) as image:
        assert image.format == "PNG"
        width = MOMENTS * PANEL_IN[0] * DPI
        height = (2 * (PANEL_IN[1] + ROW_TITLE_IN) + LEGEND_IN + 0.4) * DPI
        assert abs(image.size[0] - width) <= 1 and abs(image.size[1] - height) <= 1
        pixels = np.asarray(image.convert("RGB"))
    # drawn, not blank: the map's greys, the ego's red and the plans' purple are all there
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 50
    red = (pixels[..., 0] > 180) & (pixels[..., 1] < 80) & (pixels[..., 2] < 80)
    assert red.sum() > 200


def test_moments_include_the_first_infraction(drt_cache: SceneCache, episodes: Path) -> None:
    from drift.closed_loop.figures import _load

    token = drt_cache.tokens[0]
    episode = _load(episodes / "episodes", token, drt_cache)
    episode.info = {**episode.info, "first_infraction_s": 1.3, "first_collision_s": 1.3}
    steps = _moments(episode)
    assert steps[0] == 0 and steps[-1] == len(episode.states) - 1 and 13 in steps
    assert len(steps) == MOMENTS


def test_missing_episode_is_one_line(drt_cache: SceneCache, episodes: Path, tmp_path: Path) -> None:
    with pytest.raises(DriftError, match="no episode nope"):
        episode_figure(drt_cache.root, episodes, ["nope"], tmp_path / "x.png")
    with pytest.raises(DriftError, match="no episode files"):
        pick_episodes(tmp_path)
