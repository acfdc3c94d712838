"""Run a registered agent or a trained checkpoint over a scene cache; write the predictions file."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig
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


def scene_noise(token: str, seed: int, shape: tuple[int, ...]) -> torch.Tensor:
    """Noise of one scene from (seed, token) only: a scene's proposals do not depend on the
    batch it is predicted in, and ``--seed`` changes every scene's draw (paper Table III)."""
    generator = torch.Generator().manual_seed((int(token[:15], 16) * 1_000_003 + seed) % 2**63)
    return torch.randn(shape, generator=generator)


REWRITE_HINT = "rerun the run's drift-train command (it rewrites model.pt from its finished stages)"


def load_weights(path: Path) -> dict[str, torch.Tensor]:
    """A run's ``model.pt`` (a state dict of tensors); a truncated or foreign file is one line."""
    from drift.errors import DriftError

    try:
        state = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as exc:  # truncated zip, garbage, a pickle that is not plain tensors
        text = str(exc).strip()
        reason = text.splitlines()[0].split(". ")[0][:100] if text else type(exc).__name__
        raise DriftError(f"{path}: not a readable checkpoint ({reason}); {REWRITE_HINT}") from None
    if not isinstance(state, dict) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()
    ):
        raise DriftError(f"{path}: not a state dict of tensors; {REWRITE_HINT}")
    return state


def check_state(
    run_dir: Path, expected: dict[str, torch.Tensor], state: dict[str, torch.Tensor]
) -> None:
    """Refuse weights that do not fit the built model, naming the first mismatching parameter:
    a ``--set`` that changes the architecture (``model.dim=64``), or an edited config.yaml."""
    from drift.errors import DriftError

    for name, tensor in expected.items():
        if name not in state:
            problem = "missing from the checkpoint"
        elif tuple(state[name].shape) != tuple(tensor.shape):
            problem = (
                f"shape {tuple(state[name].shape)} in the checkpoint, {tuple(tensor.shape)} "
                "in the model the config builds"
            )
        else:
            continue
        break
    else:
        extra = sorted(set(state) - set(expected))
        if not extra:
            return
        name, problem = extra[0], "in the checkpoint but not in the model the config builds"
    raise DriftError(
        f"{run_dir}: the weights do not match the model its config builds (parameter {name}: "
        f"{problem}); drop --set overrides that change the architecture, or restore the run's "
        "config.yaml"
    )


def load_trained_planner(
    run_dir: str | Path, overrides: list[str] | None = None
) -> tuple[DictConfig, torch.nn.Module, Any]:
    """(config with the inference ``overrides``, planner with the run's final weights loaded
    strictly, PCA) of a trained run: what drift-predict and the grid's latency cells run.

    ``overrides`` change inference only (``model.aggregator.name=mean``,
    ``model.inference.counts=[16,8]``, …); weights that do not fit the built model are refused.
    """
    from drift.config import apply_overrides, validate
    from drift.errors import DriftError
    from drift.model.pca import TrajectoryPCA
    from drift.train.module import build_model
    from drift.train.run import ANCHORS_FILE, load_anchors
    from drift.train.rundir import load_run_config

    run_dir = Path(run_dir)
    trained = load_run_config(run_dir)
    cfg = apply_overrides(trained, overrides)
    validate(cfg)
    weights_path = run_dir / "checkpoints" / "model.pt"
    if not weights_path.exists():
        raise DriftError(
            f"{run_dir}: no final weights {weights_path.name}; finish drift-train first"
        )
    pca = TrajectoryPCA.load(run_dir / "pca.npz")
    # the model is built with the proposal set it was trained with (the Aggregation Head's α
    # groups, a diffusion head's slot α); an inference α mix or count is pooled by the nearest
    # trained group (components/aggregators/learned.py)
    trained_set = trained.model.inference
    built = apply_overrides(
        cfg,
        [
            f"model.inference.alphas={list(trained_set.alphas)}",
            f"model.inference.counts={list(trained_set.counts)}",
        ],
    )
    anchors_path = run_dir / ANCHORS_FILE  # a generator's fitted anchors (drift/train/run.py)
    anchors = load_anchors(anchors_path) if anchors_path.exists() else None
    model = build_model(built, pca, anchors)
    state = load_weights(weights_path)
    if cfg.model.planner == "drift" and not any(
        k.startswith("aggregator.") for k in model.state_dict()
    ):  # e.g. `mean` on the full model's checkpoint (paper Table IV)
        state = {k: v for k, v in state.items() if not k.startswith("aggregator.")}
    check_state(run_dir, model.state_dict(), state)
    model.load_state_dict(state)
    model.eval()
    return cfg, model, pca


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
    from drift.model.planner import inference_alpha
    from drift.train.data import SceneDataset, collate

    cfg, model, pca = load_trained_planner(run_dir, overrides)
    is_drift = cfg.model.planner == "drift"
    dataset = SceneDataset(scenes_dir, pca, progress=progress, with_frames=is_drift)
    if is_drift:
        inf = cfg.model.inference
        alpha_row = inference_alpha(1, list(inf.alphas), list(inf.counts))[0]
        noise_dim = getattr(model.generator, "noise_dim", None)
    poses, proposals = [], []
    size = int(cfg.train.predict_batch_size)
    loader = torch.utils.data.DataLoader(dataset, batch_size=size, collate_fn=collate)
    with torch.no_grad():
        for batch in tqdm(loader, desc="predict", unit="batch", disable=not progress):
            b = batch["ego"].shape[0]
            if not is_drift:
                poses.append(model(batch)["trajectory"].numpy())
                continue
            alpha = alpha_row.expand(b, -1)
            noise = None
            if noise_dim is not None:
                tokens = [dataset.tokens[i] for i in batch["index"].tolist()]
                noise = torch.stack(
                    [scene_noise(t, seed, (alpha.shape[1], noise_dim)) for t in tokens]
                )
            outputs = model(batch, alpha, noise)
            poses.append(outputs["trajectory"].numpy())
            if outputs["p"] is not None:
                proposals.append(outputs["p"].numpy())
    extra = {}
    if proposals:
        extra = {
            "proposals": np.concatenate(proposals).astype(np.float32),
            "proposal_alpha": alpha_row.numpy().astype(np.float32),
        }
    stacked = np.concatenate(poses) if poses else np.zeros((0, 8, 3), np.float32)
    save_predictions(out, dataset.tokens, stacked, **extra)
    return len(dataset)
