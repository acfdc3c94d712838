"""A profile's splits, built on demand, with the scorer's curation hook wired in.

drift/data builds a scene cache from any source and knows nothing of scoring; which splits a
profile needs, where they live, and that evaluation splits get the scorer's metric-cache fields
and curation at build time is orchestration, so it lives here (ARCHITECTURE.md "Dependency
rules"). The hook is passed to the builder as the function itself, never as a string.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

from drift.data.build import Hook, build_cache
from drift.scoring.curation import annotate as ANNOTATE_HOOK  # noqa: N812 (a constant: the hook)

__all__ = [
    "ANNOTATE_HOOK",
    "SECONDS_PER_SCENE_2_WORKERS",
    "announce_build",
    "annotation_hook",
    "data_root",
    "ensure_splits",
    "split_dir",
]


def annotation_hook(
    cfg: Any, split: str | None = None
) -> tuple[Hook | None, dict[str, Any] | None]:
    """The build-time hook and its config from ``data.curation``: None when metric_cache is off
    or ``split`` is not one of ``data.curation.splits`` (training splits need no metric cache)."""
    from omegaconf import OmegaConf

    curation = OmegaConf.to_container(cfg.data.curation, resolve=True)
    if not curation["metric_cache"] or (split is not None and split not in curation["splits"]):
        return None, None
    if cfg.data.source == "navsim":
        # NAVSIM's filters already select the scenes (navsim.md §1.7): metric cache only
        curation["enabled"] = False
    return ANNOTATE_HOOK, curation


def split_dir(data_root: str | Path, source: str, split: str, profile: str = "cpu") -> Path:
    """``data/synth/test`` for the default profile, ``data/synth/smoke-test`` for another."""
    return Path(data_root) / source / (split if profile == "cpu" else f"{profile}-{split}")


def data_root(cli_value: str | None, config_value: str) -> Path:
    """--data-dir beats DRIFT_DATA beats the config's data.root (ARCHITECTURE.md profiles)."""
    return Path(cli_value or os.environ.get("DRIFT_DATA") or config_value)


# Build time per scene of the embedded benchmark with 2 workers on the 2-vCPU AMD EPYC project
# machine (README "Splits": 2,000 uncurated train scenes in 10 min 18 s; curated val / test about
# 10 min per 1,000 kept scenes, PDM-Closed and curation at build time). Only for the estimate a
# first build announces; remeasure when the build gets faster (issue 15).
SECONDS_PER_SCENE_2_WORKERS = {"plain": 0.31, "curated": 0.6}


def announce_build(spec: Any, path: Path, curated: bool, workers: int, source: str) -> str:
    """The line a command prints before it builds a missing split: what, where, about how long."""
    per_scene = SECONDS_PER_SCENE_2_WORKERS["curated" if curated else "plain"]
    minutes = spec.scenes * per_scene * 2 / max(1, min(workers, os.cpu_count() or 1)) / 60
    resume = " (resuming an interrupted build)" if (path / "build.json").exists() else ""
    kind = "curated " if curated else ""
    estimate = f"about {minutes:.0f} min" if minutes >= 1 else "under a minute"
    return (
        f"building the {spec.split} split{resume}: {spec.scenes:,} {kind}{source} scenes "
        f"(seed {spec.seed}) into {path}, {estimate} with {workers} worker(s) (measured on 2 cores); "
        "an interrupted build resumes when the command is rerun"
    )


def ensure_splits(
    cfg: Any,
    root: Path,
    workers: int = 1,
    progress: bool = True,
    only: list[str] | None = None,
) -> dict[str, Path]:
    """Build every split the profile names (or those of ``only``) not yet in the data directory."""
    from omegaconf import OmegaConf

    source_config = OmegaConf.to_container(getattr(cfg.data, cfg.data.source), resolve=True)
    paths = {}
    for spec in cfg.data.splits:
        if only is not None and spec.split not in only:
            continue
        annotate, annotate_config = annotation_hook(cfg, spec.split)
        path = split_dir(root, cfg.data.source, spec.split, cfg.profile)
        if not (path / "manifest.json").exists():
            curated = annotate is not None and bool(annotate_config.get("enabled", False))
            print(announce_build(spec, path, curated, workers, cfg.data.source), file=sys.stderr)
        build_cache(
            cfg.data.source, spec.split, spec.scenes, spec.seed, path, cfg.data.image_width,
            source_config, workers, progress, annotate, annotate_config,
        )  # fmt: skip
        paths[spec.split] = path
    return paths
