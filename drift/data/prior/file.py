"""The stored prior of a scene cache: where it lives (``prior_path``: the derived-data cache,
never the scene cache), reading it (``Prior``, ``load_prior``) and drawing one scene's set
(``draw_prior``, paper Fig. 2). The file's arrays are listed in ``drift.data.prior``'s docstring.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from drift.data.atomic import atomic_write_with
from drift.data.cache import SceneCache
from drift.data.derived import derived_dir
from drift.errors import CacheError

PRIOR_FILE = "prior.npz"


def prior_path(scenes_dir: str | Path) -> Path:
    """Where the prior of a scene cache lives: the one place every writer and reader asks
    (``<derived cache>/<content hash>/prior.npz``, drift/data/derived.py)."""
    return derived_dir(scenes_dir) / PRIOR_FILE


def stored_meta(path: Path) -> dict[str, Any] | None:
    """The ``meta`` of a stored prior (hashes, parameters), None when it cannot be read."""
    try:
        with np.load(path, allow_pickle=False) as data:
            return json.loads(str(data["meta"]))
    except (OSError, ValueError, KeyError):
        return None


class Prior:
    """A cache's stored prior. ``get(token)`` → (trajectories (32, 8, 2) float32 local, count)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            with np.load(self.path, allow_pickle=False) as data:
                self.tokens = data["tokens"]  # (N,) str
                self.trajectories = data["trajectories"]  # (N, 32, 8, 2) float32
                self.count = data["count"]  # (N,) int16
                self.mask = data["mask"]  # (N, 32) bool
                self.source_index = data["source_index"]  # (N, 32) int32 into pool_tokens
                self.pool_tokens = data["pool_tokens"]  # (P,) str
                self.admissible = data["admissible"]  # (N,) int32
                self.meta = json.loads(str(data["meta"]))
        except (OSError, ValueError, KeyError) as exc:
            raise CacheError(
                f"{self.path}: unreadable prior ({type(exc).__name__}); delete it and rerun "
                "`drift-data prior --scenes DIR`"
            ) from None
        self._row = {str(t): i for i, t in enumerate(self.tokens)}

    def __len__(self) -> int:
        return len(self.tokens)

    def __contains__(self, token: str) -> bool:
        return token in self._row

    def row(self, token: str) -> int:
        try:
            return self._row[token]
        except KeyError:
            raise CacheError(f"{self.path}: no prior for scene {token!r}") from None

    def get(self, token: str) -> tuple[np.ndarray, int]:
        """(trajectories (32, 8, 2) float32, count): slots ≥ count repeat earlier ones."""
        i = self.row(token)
        return self.trajectories[i], int(self.count[i])

    def summary(self) -> str:
        s, k = self.meta["stats"], self.meta["params"]["num_trajectories"]
        return (
            f"{self.path}: {s['scenes']} scenes, pool {s['pool_scenes']} ({self.meta['pool_path']}), "
            f"mean admissible {s['mean_admissible']:.1f} of {s['mean_candidates']:.1f} candidates, "
            f"{s['short']} scenes with < {k} ({s['empty']} with none), {s['seconds']:.1f} s "
            f"({s['scenes_per_s']:.0f} scenes/s with {s['workers']} worker(s); "
            f"≈ {s['estimate_100k_s'] / 60:.0f} min for 100k scenes), computed {self.meta['created']}"
        )


def load_prior(scenes_dir: str | Path) -> Prior:
    """The stored prior of a cache; raises when missing or computed for other content."""
    path = prior_path(scenes_dir)
    if not path.exists():
        raise CacheError(f"{path}: no prior; run `drift-data prior --scenes {scenes_dir}`")
    prior = Prior(path)
    if prior.meta.get("scenes_hash") != SceneCache(scenes_dir).content_hash:
        raise CacheError(
            f"{path}: computed for another cache content; rerun `drift-data prior --scenes {scenes_dir}`"
        )
    return prior


def draw_prior(scenes_dir: str | Path, token: str | None, out: str | Path) -> str:
    """PNG of one scene's prior set over its BEV map (``drift-data show`` style; paper Fig. 2)."""
    from drift.data.show import draw_bev, plt  # show.py selects the Agg backend first

    cache, prior = SceneCache(scenes_dir), load_prior(scenes_dir)
    if not len(cache):
        raise CacheError(f"{scenes_dir}: empty cache")
    token = token or cache.tokens[0]
    trajectories, count = prior.get(token)
    fig, ax = plt.subplots(figsize=(6.5, 6.5), dpi=130)
    draw_bev(ax, cache, token)
    colors = plt.get_cmap("viridis")(np.linspace(0, 1, max(count, 1)))
    for trajectory, color in zip(trajectories[:count], colors, strict=False):
        ax.plot(-trajectory[:, 1], trajectory[:, 0], color=color, lw=1.0, marker=".", ms=3,
                alpha=0.85, zorder=11)  # fmt: skip
    ax.plot([], [], color=colors[0], lw=1.0, label=f"prior ({count} of {len(trajectories)})")
    ax.legend(loc="lower left", fontsize=7, framealpha=0.8)
    row = prior.row(token)
    ax.set_title(f"{token}: {count} trajectories, {prior.admissible[row]} admissible", fontsize=9)
    atomic_write_with(out, lambda handle: fig.savefig(handle, format="png", bbox_inches="tight"))
    plt.close(fig)
    return str(out)
