"""load_planner: the one loader of a trained planner (drift-predict, latency cells, drift-bench).

A run directory (drift/train/run.py) holds config.yaml (resolved), pca.npz, anchors.npz (a
generator with fitted anchors only) and checkpoints/model.pt (a state dict of tensors). The
loader builds the planner its config describes, with the runtime ``overrides`` applied, loads
the weights strictly (a weight that does not fit is one line naming the parameter) and returns
it in eval mode. No Lightning import: drift-predict starts fast.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import torch
from omegaconf import DictConfig

from drift.errors import DriftError
from drift.model.pca import TrajectoryPCA

MODEL_FILE = "checkpoints/model.pt"  # the final weights drift-train writes (drift/train/run.py)
REWRITE_HINT = "rerun the run's drift-train command (it rewrites model.pt from its finished stages)"


class TrainedPlanner(NamedTuple):
    """What :func:`load_planner` returns; unpacks as ``cfg, model, pca``."""

    cfg: DictConfig  # the run's config with the runtime overrides applied, validated
    model: torch.nn.Module  # the planner, final weights loaded strictly, eval mode, on the CPU
    pca: TrajectoryPCA  # the run's fitted PCA (the dataset needs it for targets)


def load_weights(path: Path) -> dict[str, torch.Tensor]:
    """A run's ``model.pt`` (a state dict of tensors); a truncated or foreign file is one line."""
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


def load_planner(run_dir: str | Path, overrides: Sequence[str] | None = ()) -> TrainedPlanner:
    """(config with the runtime ``overrides``, planner with the run's final weights loaded
    strictly and in eval mode, PCA) of a trained run.

    ``overrides`` are runtime settings (``model.aggregator.name=mean``,
    ``model.inference.counts=[16,8]``, …); one that changes the architecture is refused, since
    the weights would not fit. None is no overrides.
    """
    from drift.config import apply_overrides, validate
    from drift.model.anchors import ANCHORS_FILE, load_anchors
    from drift.model.build import build_model
    from drift.train.rundir import load_run_config

    run_dir = Path(run_dir)
    cfg = apply_overrides(load_run_config(run_dir), list(overrides or ()))
    validate(cfg)
    weights_path = run_dir / MODEL_FILE
    if not weights_path.exists():
        raise DriftError(
            f"{run_dir}: no final weights {weights_path.name}; finish drift-train first"
        )
    pca = TrajectoryPCA.load(run_dir / "pca.npz")
    anchors_path = run_dir / ANCHORS_FILE  # a generator's fitted anchors (drift/model/anchors.py)
    anchors = load_anchors(anchors_path) if anchors_path.exists() else None
    # runtime overrides build the model as they say: model.inference sizes no parameter (the
    # α groups are model.alpha_groups, an architecture key), so nothing is undone here
    model = build_model(cfg, pca, anchors)
    state = load_weights(weights_path)
    if not any(k.startswith("aggregator.") for k in model.state_dict()):
        # an aggregator without weights (`mean`) on the full model's checkpoint (Table IV)
        state = {k: v for k, v in state.items() if not k.startswith("aggregator.")}
    check_state(run_dir, model.state_dict(), state)
    model.load_state_dict(state)
    model.eval()
    return TrainedPlanner(cfg, model, pca)
