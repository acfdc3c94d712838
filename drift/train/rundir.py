"""The run directory (ARCHITECTURE.md contracts): config.yaml, data.json, env.json, pca.npz,
checkpoints/, metrics.csv, predictions/, scores/, summary.json.

A rerun into an existing run directory resumes it, so what made the run is checked first and a
mismatch is refused before anything is written: the resolved config (config.yaml) and the data
(data.json: the train and val caches by path and content hash; stage 1 on one split and stage 2
on another would be a model of neither)."""

from __future__ import annotations

import csv
import json
import os
import platform
import subprocess
from importlib import metadata
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from drift.data.atomic import atomic_write_bytes, atomic_write_json
from drift.errors import DriftError

PACKAGES = ("drift-planner", "torch", "lightning", "numpy", "scipy", "shapely", "omegaconf")


def git_sha() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
            cwd=Path(__file__).resolve().parents[2],
        )  # fmt: skip
        sha = out.stdout.strip()
        if not sha:
            return "unknown"
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "--", ".", ":!reports"],
            capture_output=True, text=True, timeout=5, cwd=Path(__file__).resolve().parents[2],
        )  # fmt: skip
        # uncommitted changes to tracked files ran; reports/ is generated output, not code
        return sha + ("-dirty" if status.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def cpu_model() -> str:
    """Linux: the CPU model ("AMD EPYC 7B13"), more useful than the architecture."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def device_name() -> str:
    import torch  # here, not at the top: reading a run directory needs no torch (issue 15)

    if torch.cuda.is_available():
        return torch.cuda.get_device_name(0)
    return cpu_model()


def environment() -> dict:
    import torch

    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {
        "git_sha": git_sha(),
        "packages": versions,
        "python": platform.python_version(),
        "device": device_name(),
        "cuda": torch.cuda.is_available(),
        "threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
    }


DATA_FILE = "data.json"


def cache_record(scenes_dir: str | Path | None) -> dict | None:
    """What identifies a scene cache for a run: its content hash (the manifest's sha256 over
    every shard and map); path, split and size say which one it was to a reader."""
    if scenes_dir is None:
        return None
    from drift.data.cache import SceneCache

    cache = SceneCache(scenes_dir)
    return {
        "path": str(Path(scenes_dir).resolve()),
        "content_hash": cache.content_hash,
        "split": cache.split,
        "scenes": len(cache),
    }


def data_record(scenes_dir: str | Path, val_dir: str | Path | None = None) -> dict:
    """data.json's content: the train and val caches of a run (val None when not given)."""
    return {"train": cache_record(scenes_dir), "val": cache_record(val_dir)}


def _describe(record: dict | None) -> str:
    if record is None:
        return "none"
    return f"{record['path']} (content {str(record['content_hash'])[:12]})"


def same_config(saved_text: str, cfg: DictConfig) -> bool:
    """Whether a run directory's config.yaml is ``cfg``: the same text, or the same config read
    as config hashes read it (drift/config.py hash_form: renamed keys, execution switches and
    a new unweighted loss section change nothing), so code that added a key resumes the runs
    it made before."""
    if saved_text == OmegaConf.to_yaml(cfg, resolve=True):
        return True
    from drift.config import hash_form, saved_config

    try:
        saved = saved_config(OmegaConf.create(saved_text))
    except Exception:  # noqa: BLE001 - an unreadable or foreign config.yaml is another config
        return False

    def form(config: DictConfig) -> dict:
        return hash_form(OmegaConf.to_container(config, resolve=True))

    return form(saved) == form(cfg)


def check_run_dir(out: str | Path, cfg: DictConfig, data: dict | None = None) -> None:
    """Refuse a run directory made by a different config or on other data (``data``: a
    :func:`data_record`); nothing is written, so no result is overwritten or mixed. The same
    content at another path (a moved or copied cache) is the same data. A run directory from
    before data.json was written has nothing to compare with and is accepted."""
    config_path = Path(out) / "config.yaml"
    if config_path.exists() and not same_config(config_path.read_text(), cfg):
        raise DriftError(
            f"{config_path}: the run directory holds a run with a different config; "
            "use a new --out or delete it"
        )
    data_path = Path(out) / DATA_FILE
    if data is None or not data_path.exists():
        return
    try:
        stored = json.loads(data_path.read_text())
        stored = {role: stored[role] for role in ("train", "val")}
    except (OSError, ValueError, KeyError, TypeError):
        raise DriftError(
            f"{data_path}: unreadable record of the run's data; restore it or use a new --out"
        ) from None
    for role in ("train", "val"):
        old, new = stored[role], data[role]
        old_hash = old.get("content_hash") if isinstance(old, dict) else None
        new_hash = new.get("content_hash") if new is not None else None
        if old_hash != new_hash:
            flag = "--scenes" if role == "train" else "--val-scenes"
            raise DriftError(
                f"{data_path}: this run was trained on other data: {role} cache "
                f"{_describe(old if isinstance(old, dict) else None)}, now {_describe(new)}; "
                f"rerun with the run's {flag} or use a new --out"
            )


def prepare_run_dir(out: str | Path, cfg: DictConfig, data: dict | None = None) -> Path:
    """Create the run directory, or check that an existing one was made by the same config
    and data (then the run resumes); a mismatch is refused, so no result is overwritten."""
    root = Path(out)
    text = OmegaConf.to_yaml(cfg, resolve=True)
    config_path = root / "config.yaml"
    check_run_dir(root, cfg, data)
    if not config_path.exists():
        root.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(config_path, text.encode())
    if data is not None and not (root / DATA_FILE).exists():
        atomic_write_json(root / DATA_FILE, data)
    atomic_write_json(root / "env.json", environment())
    return root


def load_run_config(run_dir: str | Path) -> DictConfig:
    path = Path(run_dir) / "config.yaml"
    if not path.exists():
        raise DriftError(f"{run_dir}: not a run directory (no config.yaml); train with drift-train")
    from omegaconf.errors import OmegaConfBaseException
    from yaml import YAMLError

    from drift.config import saved_config

    try:
        return saved_config(OmegaConf.load(path))
    except (YAMLError, OmegaConfBaseException, UnicodeDecodeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise DriftError(
            f"{path}: not a valid run config ({first}); restore the config.yaml drift-train "
            "wrote (it must match the run's weights)"
        ) from None


def merge_metrics(root: Path, stage_dirs: list[tuple[int, Path]]) -> None:
    """One metrics.csv at the run root from the per-stage CSVLogger files (a `stage` column)."""
    rows: list[dict] = []
    columns: list[str] = ["stage"]
    for stage, path in stage_dirs:
        if not path.exists():
            continue
        with open(path, newline="") as handle:
            for row in csv.DictReader(handle):
                rows.append({"stage": stage, **row})
                columns += [c for c in row if c not in columns]
    if not rows:
        return
    import io

    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns)
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_bytes(root / "metrics.csv", buffer.getvalue().encode())


def write_stage_times(root: Path, times: dict[str, float]) -> None:
    path = root / "train_time.json"
    previous = json.loads(path.read_text()) if path.exists() else {}
    atomic_write_json(path, previous | times)
