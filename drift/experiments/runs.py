"""Shared training runs, keyed by their train data and resolved config, for grids and sweeps.

A training run lives at ``<runs>/_train/<profile>/<data key>/<config hash>/seed_<s>/`` (a
drift-train run directory; the data key is the train cache's content hash): two grid cells or
sweep trials that resolve to the same training config on the same train scenes share it, so
nothing trains twice, and a grid on other data never reuses a model (or a stage 1) trained on
these (issue 13 item 5; drift-train itself refuses a resume on other data, data.json). A run is claimed with a file lock (``filelock``; the OS drops it when
the holder dies), so two workers never train it at the same time; the second waits and reuses it.
"""

from __future__ import annotations

import copy
import hashlib
import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from filelock import FileLock
from omegaconf import DictConfig, OmegaConf

from drift.data.atomic import atomic_write_bytes, atomic_write_json
from drift.errors import DriftError

TRAIN_DIR = "_train"
HASH_CHARS = 12


@dataclass(frozen=True)
class Splits:
    """The scene caches an experiment reads: train (fits PCA and model), val (sweep objective,
    optional training loss curve), test (grid tables)."""

    train: Path
    val: Path | None
    test: Path | None

    def get(self, split: str) -> Path:
        path = getattr(self, split, None)
        if path is None:
            raise DriftError(f"no {split} scene cache for this experiment; build or pass it")
        return Path(path)


def resolve_splits(
    cfg: DictConfig,
    data_dir: str | None,
    workers: int,
    progress: bool,
    needed: tuple[str, ...] = ("train", "val", "test"),
) -> Splits:
    """The profile's splits among ``needed``, built first when missing from the data directory
    (a grid scored on test does not build val; a sweep's objective needs val)."""
    from drift.experiments.splits import data_root, ensure_splits

    names = [s.split for s in cfg.data.splits]
    roles = {"train": names[0], "val": "val" if "val" in names else None}
    evaluation = [n for n in names if n in ("test", "navtest")]
    roles["test"] = evaluation[0] if evaluation else None
    wanted = [roles[r] for r in needed if roles.get(r) is not None]
    paths = ensure_splits(cfg, data_root(data_dir, cfg.data.root), workers, progress, wanted)
    return Splits(**{role: paths.get(name) if name else None for role, name in roles.items()})


def config_hash(cfg: DictConfig) -> str:
    """Hash of the resolved config without its seed (the seed is the run's folder)."""
    data: Any = OmegaConf.to_container(cfg, resolve=True)
    data.pop("seed", None)
    for source in ("synth", "navsim"):  # only the configured source's block shapes the data
        if source != data["data"]["source"]:
            data["data"].pop(source, None)
    return _hash(data)


def data_key(train: str | Path) -> str:
    """The train cache's content hash, shortened as config hashes are: what a shared training
    run was trained on (the path is not: a moved cache is the same data)."""
    from drift.data.cache import SceneCache

    return SceneCache(train).content_hash[:HASH_CHARS]


def _hash(data: dict) -> str:
    from drift.config import hash_form  # renamed keys hash as before (a rename orphans no run)

    text = OmegaConf.to_yaml(OmegaConf.create(hash_form(data)))
    return hashlib.sha256(text.encode()).hexdigest()[:HASH_CHARS]


# config entries stage 1 never reads (paper §IV-B: stage 1 is the drift loss alone): two runs
# that differ only in these share one stage 1 (the Table IV pair Full / w/o Road)
STAGE2_ONLY = (
    ("losses", "trajectory"),
    ("losses", "road"),
    ("losses", "stage2_weights"),
    ("train", "stage2_epochs"),
)
STAGE1_FILES = ("pca.npz", "anchors.npz", "checkpoints/stage1/weights.pt")


def stage1_key(config: DictConfig | dict, train: str | Path) -> str:
    """Hash of what stage 1 depends on: the train data (:func:`data_key`) and the config
    without its seed and stage-2-only entries."""
    data: Any = (
        OmegaConf.to_container(config, resolve=True)
        if isinstance(config, DictConfig)
        else copy.deepcopy(config)
    )
    data.pop("seed", None)
    for section, key in STAGE2_ONLY:
        data.get(section, {}).pop(key, None)
    data["_train_data"] = data_key(train)
    return _hash(data)


def stage1_siblings(runs: str | Path, cfg: DictConfig, train: str | Path) -> list[Path]:
    """Other training runs of the same profile, seed and train data whose stage 1 is ``cfg``'s
    stage 1 (runs on other data live under another data key; data.json is checked as well)."""
    own = train_run_dir(runs, cfg, train)
    key = stage1_key(cfg, train)
    found = []
    for config_path in sorted(own.parents[1].glob(f"*/seed_{int(cfg.seed)}/config.yaml")):
        run_dir = config_path.parent
        if run_dir == own or not _same_train_data(run_dir, train):
            continue
        if stage1_key(OmegaConf.to_container(OmegaConf.load(config_path)), train) == key:
            found.append(run_dir)
    return found


def _same_train_data(run_dir: Path, train: str | Path) -> bool:
    """Whether the run's data.json names the train cache's content (False when unreadable)."""
    try:
        record = json.loads((run_dir / "data.json").read_text())
        return record["train"]["content_hash"][:HASH_CHARS] == data_key(train)
    except (OSError, ValueError, KeyError, TypeError):
        return False


def stage1_done(run_dir: Path) -> bool:
    return (run_dir / "checkpoints" / "stage1" / "done").exists()


def adopt_stage1(run_dir: Path, donor: Path) -> None:
    """Copy a finished stage 1 (PCA, anchors, weights, logs) from ``donor``: training it again
    would give the same weights (same seed, data and code; drift/train/run.py is deterministic)."""
    for name in STAGE1_FILES:
        source = donor / name
        if source.exists():
            (run_dir / name).parent.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(run_dir / name, source.read_bytes())
    for logs in sorted((donor / "logs").glob("stage1*")):
        shutil.copytree(logs, run_dir / "logs" / logs.name, dirs_exist_ok=True)
    times = donor / "train_time.json"
    if times.exists():
        stage1 = {k: v for k, v in json.loads(times.read_text()).items() if k == "stage1_s"}
        atomic_write_json(run_dir / "train_time.json", stage1 | {"stage1_from": str(donor)})
    (run_dir / "checkpoints" / "stage1" / "done").write_text(f"copied from {donor}\n")


def train_run_dir(runs: str | Path, cfg: DictConfig, train: str | Path) -> Path:
    """The shared training run of ``cfg`` on the train cache ``train``."""
    profile = Path(runs) / TRAIN_DIR / str(cfg.profile)
    return profile / data_key(train) / config_hash(cfg) / f"seed_{int(cfg.seed)}"


def is_trained(run_dir: Path) -> bool:
    from drift.train.run import MODEL_FILE

    return (run_dir / MODEL_FILE).exists()


def ensure_trained(
    cfg: DictConfig,
    runs: str | Path,
    splits: Splits,
    progress: bool = True,
    before_train: Callable[[], None] | None = None,
) -> Path:
    """The training run of ``cfg`` under ``runs``: trained (or resumed) now unless finished.

    Blocks while another worker holds the run's lock, then reuses what it trained.
    ``before_train``: called with the run claimed and any stage 1 adopted, just before training
    (a multi-task SLURM job lets its other DDP ranks start then: drift/executors/cells.py).
    """
    from drift.train.run import train

    run_dir = train_run_dir(runs, cfg, splits.train)
    if is_trained(run_dir):
        return run_dir
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(run_dir) + ".lock"):
        if not is_trained(run_dir):
            if not stage1_done(run_dir) and not (run_dir / "config.yaml").exists():
                siblings = stage1_siblings(runs, cfg, splits.train)
                donor = next((d for d in siblings if stage1_done(d)), None)
                if donor is not None:
                    adopt_stage1(run_dir, donor)
            if before_train is not None:
                before_train()
            train(cfg, run_dir, splits.train, None, progress=progress)
    return run_dir


def score_split(
    scenes_dir: Path, predictions_path: Path, out_dir: Path, progress: bool = True
) -> dict[str, Any]:
    """drift-eval's library path: per-scene CSVs and summary.json (PDMS v1.1 and EPDMS v2.2)."""
    from drift.data.cache import SceneCache
    from drift.data.predictions import load_predictions
    from drift.scoring.evaluate import evaluate, write_scores

    cache = SceneCache(scenes_dir)
    results = evaluate(scenes_dir, load_predictions(predictions_path), progress=progress)
    meta = {
        "scenes_dir": str(scenes_dir),
        "split": cache.split,
        "content_hash": cache.content_hash,
        "predictions": str(predictions_path),
    }
    return write_scores(out_dir, results, meta)


def diagnose_split(root: Path, split: str, scenes: Path, progress: bool) -> dict | None:
    """The proposal diagnostics of a cell's predictions (``proposals/<split>/``), or None when
    the planner has no proposal set (an agent, ``generator=none``, the ego-status MLP)."""
    from drift.data.predictions import load_predictions
    from drift.scoring.proposals import proposal_diagnostics

    predictions = root / "predictions" / f"{split}.npz"
    if "proposals" not in load_predictions(predictions):
        return None
    return proposal_diagnostics(scenes, predictions, root / "proposals" / split, progress=progress)
