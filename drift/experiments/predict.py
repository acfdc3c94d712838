"""Run a registered agent over a scene cache and write the predictions file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from drift.data.cache import SceneCache
from drift.data.predictions import save_predictions
from drift.registry import AGENTS


def predict_agent(
    agent_name: str, scenes_dir: str | Path, out: str | Path, progress: bool = True
) -> int:
    """Predict every scene of the cache with ``agent_name``; returns the number of scenes."""
    agent = AGENTS.create(agent_name)
    cache = SceneCache(scenes_dir)
    tokens, poses = [], []
    for scene in tqdm(
        cache, total=len(cache), desc=f"predict {agent_name}", unit="scene", disable=not progress
    ):
        tokens.append(scene.token)
        poses.append(agent.plan(scene))
    save_predictions(out, tokens, np.stack(poses) if poses else np.zeros((0, 8, 3), np.float32))
    return len(tokens)
