"""A generator's fitted trajectory anchors (DiffusionDrive's K-means anchors, methods.md §2.1):
how many a config asks for, the fit, and the run directory's ``anchors.npz``.

In drift/model (not drift/train) because loading a trained planner needs them and must not
import Lightning (drift/model/checkpoint.py).
"""

from __future__ import annotations

import inspect
import io
from pathlib import Path

import numpy as np
from omegaconf import DictConfig

from drift.data.atomic import atomic_write_bytes
from drift.errors import DriftError

ANCHORS_FILE = "anchors.npz"
ANCHOR_KMEANS_ITERATIONS = 100  # Lloyd iterations of the anchors' K-means (methods.md §2.1)


def anchors_count(cfg: DictConfig) -> int | None:
    """The number of fitted anchors the generator takes (its ``anchors_count`` argument), or
    None when its constructor takes no ``anchors``."""
    from drift.model.build import planner_class
    from drift.model.planner import check_component_args
    from drift.registry import GENERATORS

    if not planner_class(cfg).proposes:
        return None
    name = cfg.model.generator.name
    parameters = inspect.signature(GENERATORS.get(name)).parameters
    if "anchors" not in parameters:
        return None
    args = check_component_args(GENERATORS, cfg.model.generator)
    if "anchors_count" in args:
        return int(args["anchors_count"])
    default = parameters["anchors_count"].default if "anchors_count" in parameters else None
    if not isinstance(default, int):
        raise DriftError(f"generator {name!r} takes anchors but has no default anchors_count")
    return default


def fit_anchors(positions: np.ndarray, count: int, seed: int) -> np.ndarray:
    """(count, 8, 2) K-means centres of expert positions (N, 8, 2), clustered as flattened
    16-vectors in metres (methods.md §2.1: DiffusionDrive's anchors), k-means++ seeded."""
    from scipy.cluster.vq import kmeans2

    flat = np.asarray(positions, dtype=np.float64).reshape(len(positions), -1)
    distinct = len(np.unique(flat, axis=0))
    if distinct < count:
        raise DriftError(
            f"{count} anchors need at least {count} distinct train trajectories, got {distinct}; "
            "lower model.generator.args.<name>.anchors_count or use more train scenes"
        )
    centres, _ = kmeans2(
        flat, count, iter=ANCHOR_KMEANS_ITERATIONS, minit="++", missing="warn", seed=seed
    )
    return centres.reshape(count, *np.shape(positions)[1:]).astype(np.float32)


def save_anchors(path: str | Path, anchors: np.ndarray) -> None:
    buffer = io.BytesIO()
    np.savez(buffer, anchors=np.asarray(anchors, dtype=np.float32))
    atomic_write_bytes(path, buffer.getvalue())


def load_anchors(path: str | Path) -> np.ndarray:
    """(K, 8, 2) anchors saved by drift-train (``anchors.npz``)."""
    try:
        with np.load(path) as data:
            return np.asarray(data["anchors"], dtype=np.float32)
    except (OSError, KeyError, ValueError) as exc:
        raise DriftError(f"{path}: not an anchors file ({type(exc).__name__}); refit it") from None


def load_or_fit_anchors(root: Path, scenes_dir: Path, cfg: DictConfig) -> np.ndarray | None:
    """The run's anchors (anchors.npz) or a new K-means fit on the train split's experts (the
    PCA's data, drift.model.pca.expert_positions), seeded by ``cfg.seed``; None when the
    generator takes no anchors."""
    count = anchors_count(cfg)
    if count is None:
        return None
    path = root / ANCHORS_FILE
    if path.exists():
        return load_anchors(path)
    from drift.data.cache import SceneCache
    from drift.model.pca import expert_positions

    return fit_anchors(expert_positions(SceneCache(scenes_dir)), count, int(cfg.seed))
