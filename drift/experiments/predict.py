"""Run a registered agent or a trained checkpoint over a scene cache; write the predictions file.

torch is imported by the checkpoint path only: an agent's predictions never load it (issue 15).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from drift.data.cache import SceneCache
from drift.data.predictions import save_predictions
from drift.registry import AGENTS

if TYPE_CHECKING:
    import torch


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


def scene_noise(token: str, seed: int, shape: tuple[int, ...]) -> torch.Tensor:
    """Noise of one scene from (seed, token) only: a scene's proposals do not depend on the
    batch it is predicted in, and ``--seed`` changes every scene's draw (paper Table III)."""
    import torch

    generator = torch.Generator().manual_seed((int(token[:15], 16) * 1_000_003 + seed) % 2**63)
    return torch.randn(shape, generator=generator)


def predict_checkpoint(
    run_dir: str | Path,
    scenes_dir: str | Path,
    out: str | Path,
    seed: int = 0,
    overrides: list[str] | None = None,
    progress: bool = True,
) -> int:
    """Predict every scene with a trained run's final weights; returns the number of scenes.

    ``overrides`` change inference only (``model.aggregator.name=mean``,
    ``model.inference.counts=[16,8]``, …); the weights are those of the run.
    """
    import torch

    from drift.model.checkpoint import load_planner
    from drift.train.data import SceneDataset, collate

    cfg, model, pca = load_planner(run_dir, overrides or ())
    dataset = SceneDataset(scenes_dir, pca, progress=progress, inputs=model.inputs(cfg.model))
    alpha_row = model.proposal_alpha(1)  # (1, K) the planner's proposal set, or None
    poses, proposals = [], []
    size = int(cfg.train.predict_batch_size)
    loader = torch.utils.data.DataLoader(dataset, batch_size=size, collate_fn=collate)
    with torch.no_grad():
        for batch in tqdm(loader, desc="predict", unit="batch", disable=not progress):
            noise = None
            if model.noise_dim is not None:
                tokens = [dataset.tokens[i] for i in batch["index"].tolist()]
                shape = (alpha_row.shape[1], model.noise_dim)
                noise = torch.stack([scene_noise(t, seed, shape) for t in tokens])
            outputs = model.propose(batch, noise=noise)
            poses.append(outputs["trajectory"].numpy())
            if outputs["p"] is not None:
                proposals.append(outputs["p"].numpy())
    extra = {}
    if proposals:
        extra = {
            "proposals": np.concatenate(proposals).astype(np.float32),
            "proposal_alpha": alpha_row[0].numpy().astype(np.float32),
        }
    stacked = np.concatenate(poses) if poses else np.zeros((0, 8, 3), np.float32)
    save_predictions(out, dataset.tokens, stacked, **extra)
    return len(dataset)
