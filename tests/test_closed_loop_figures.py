"""Closed-loop episode figures (issue 18 item 4): drift-sim's episode files drawn as BEV strips.

Two constant-velocity episodes of 3 s on drt_cache, then: the picks are the worst and the best
score, the figure is a PNG of its fixed size (rows × PANEL_IN at DPI), drawing again gives the
same bytes, the strip's moments include the first infraction, a missing episode is one line;
the .npz holds each box's type and each step's red lights, and one from before them still draws.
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
from drift.data.scene import AGENT_TYPES
from drift.errors import DriftError
from drift.experiments.report.figures import DPI, PANEL_IN

# one worker: the module's episodes (a SUMO re-simulation, 26 s) are driven once, not per worker
pytestmark = pytest.mark.xdist_group("test_closed_loop_figures")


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


def test_npz_holds_box_types_and_red_lights_per_step(drt_cache: SceneCache, episodes: Path) -> None:
    reds = 0
    for token in drt_cache.tokens[:2]:
        with np.load(episodes / "episodes" / f"{token}.npz") as data:  # no pickle needed
            arrays = {k: np.asarray(data[k]) for k in data.files}
        steps = len(arrays["states"])
        assert arrays["box_kind"].shape == arrays["box_step"].shape == arrays["boxes"][:, 0].shape
        assert set(arrays["box_kind"].tolist()) <= set(range(len(AGENT_TYPES)))
        walkers = arrays["box_kind"] == AGENT_TYPES.index("pedestrian")
        assert (arrays["boxes"][walkers, 3] < 1.0).all()  # SUMO's pedestrians are 0.215 m long
        assert arrays["red_step"].shape == arrays["red_lane"].shape
        assert ((arrays["red_step"] >= 0) & (arrays["red_step"] < steps)).all()
        lanes = drt_cache.map(drt_cache.scene(token).map_name).lanes
        assert all(str(lane) in lanes for lane in arrays["red_lane"])
        reds += len(arrays["red_lane"])
    assert reds > 0  # DRT's signals: some connector is red at some step


def test_npz_from_before_types_and_lights_still_draws(
    drt_cache: SceneCache, episodes: Path, tmp_path: Path
) -> None:
    token = drt_cache.tokens[0]
    old = tmp_path / "old"
    old.mkdir()
    (old / f"{token}.json").write_bytes((episodes / "episodes" / f"{token}.json").read_bytes())
    with np.load(episodes / "episodes" / f"{token}.npz") as data:
        kept = {k: data[k] for k in ("states", "plans", "human", "box_step", "boxes")}
    np.savez(old / f"{token}.npz", **kept)
    png = episode_figure(drt_cache.root, old, [token], tmp_path / "old.png")
    new = episode_figure(drt_cache.root, episodes, [token], tmp_path / "new.png")
    assert png.stat().st_size > 0 and png.read_bytes() != new.read_bytes()


def test_a_checkpoint_is_named_without_its_machines_path() -> None:
    from drift.closed_loop.planners import planner_label

    run = "checkpoint:/home/someone/runs/_train/cpu/71d25a032bc3/41c0d03528b3/seed_0"
    assert planner_label(run) == "checkpoint:…/41c0d03528b3/seed_0"
    assert planner_label("pdm_closed") == "pdm_closed"
