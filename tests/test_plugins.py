"""A plug-in package outside components/: a toy generator with its own loss and loss config.

Discovery (drift/registry.py): an installed distribution lists its modules in the entry point
group of each registry it fills (``drift.generators``, ``drift.losses``, ...); the registry
imports them by module name when it first loads. A config or grid file only names registry
entries, never a module. Here the "installed distribution" is a ``.dist-info`` folder the test
writes next to the package on PYTHONPATH, as ``pip install`` would from the package's
``[project.entry-points."drift.losses"]`` table.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from drift.data.cache import SceneCache

ROOT = Path(__file__).resolve().parents[1]
TINY = ["train.batch_size=8", "train.limit_train_batches=2", "train.log_every_n_steps=1"]

PLUGIN = '''
"""A toy proposal generator and the loss that trains it (nothing in drift/ names either)."""
import dataclasses
from dataclasses import dataclass

import torch
from torch import nn

from drift.ranges import POSITIVE, ranged
from drift.registry import GENERATORS, LOSSES


@dataclass
class ToyLossConfig:
    enabled: bool = True
    scale: float = ranged(2.0, POSITIVE)  # a toy: metres the L1 is divided by


@LOSSES.register("toy", config=ToyLossConfig)
class ToyLoss:
    def __init__(self, cfg=None, **changes):
        self.cfg = dataclasses.replace(cfg or ToyLossConfig(), **changes)

    def __call__(self, outputs, batch):
        p = outputs["p"]
        expert = torch.as_tensor(batch["expert"], device=p.device).to(p.dtype)[:, None, :, :2]
        loss = (p - expert).abs().mean() / self.cfg.scale
        return loss, {"loss": float(loss.detach())}


@GENERATORS.register("toy")
class ToyGenerator(nn.Module):
    proposal_loss = "toy"  # the stage weights' `proposal` entry trains it
    decodes_proposals = True  # p is set (drift/registry.py: Generator)
    count_arg = None  # any K in one pass

    def __init__(self, dim: int, pca=None, latent_dim: int = 8) -> None:
        super().__init__()
        self.alpha = nn.Linear(1, dim)
        self.head = nn.Linear(dim, 16)

    @classmethod
    def tiny_kwargs(cls) -> dict:
        return {}

    def forward(self, scene_tokens, nav, ego, alpha, noise=None):
        h = (nav + ego)[:, None, :] + self.alpha(alpha[..., None].to(nav.dtype))
        p = self.head(h).view(*h.shape[:2], 8, 2)
        return {"h": h, "x": None, "p": p, "alpha": alpha}
'''


def write_plugin(site: Path) -> None:
    """The package toy_drift_plugin and its distribution metadata (entry points)."""
    (site / "toy_drift_plugin").mkdir(parents=True)
    (site / "toy_drift_plugin" / "__init__.py").write_text(PLUGIN)
    meta = site / "toy_drift_plugin-0.1.dist-info"
    meta.mkdir()
    (meta / "METADATA").write_text("Metadata-Version: 2.1\nName: toy-drift-plugin\nVersion: 0.1\n")
    (meta / "entry_points.txt").write_text(
        "[drift.generators]\ntoy = toy_drift_plugin\n\n[drift.losses]\ntoy = toy_drift_plugin\n"
    )


def plugin_env(site: Path) -> dict[str, str]:
    path = os.pathsep.join([str(site), str(ROOT), os.environ.get("PYTHONPATH", "")])
    return {**os.environ, "PYTHONPATH": path}


def test_plugin_config_joins_the_schema(tmp_path: Path) -> None:
    """In a process where the plug-in is installed, losses.toy is in every resolved config
    (typed and range-checked), a grid cell names the generator, and its proposal weight goes to
    the plug-in's loss; drift/ imports no module the plug-in did not declare."""
    write_plugin(tmp_path / "site")
    code = textwrap.dedent("""
        import json, sys
        from drift.config import load_config
        from drift.errors import ConfigError
        cfg = load_config("smoke", ["model.generator.name=toy", "losses.toy.scale=3.0"])
        try:
            load_config("smoke", ["losses.toy.scale=-1"])
            refused = ""
        except ConfigError as exc:
            refused = str(exc)
        print(json.dumps({"keys": list(cfg.losses), "scale": cfg.losses.toy.scale,
                          "refused": refused, "modules": sorted(sys.modules)}))
    """)
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            env=plugin_env(tmp_path / "site"), timeout=300)  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    out = json.loads(result.stdout.strip().splitlines()[-1])
    # the built-in sections keep their order (config hashes); the plug-in's comes after
    assert out["keys"] == ["trajectory", "drift", "road", "diffusion", "bev_semantic", "toy",
                           "stage1_weights", "stage2_weights"]  # fmt: skip
    assert out["scale"] == 3.0
    assert "toy_drift_plugin" in out["modules"]  # imported by its entry points, by name
    assert "losses.toy.scale=-1.0: outside the allowed range (0, inf)" in out["refused"]


@pytest.mark.slow
def test_plugin_generator_trains_from_one_grid_line(
    tmp_path: Path, drt_cache: SceneCache, scored_cache: Path
) -> None:
    """The toy generator trains (both stages, its own loss as `proposal`), predicts and is
    scored by drift-ablate from a grid whose only cell is one line; the run's config.yaml
    carries the plug-in's section."""
    write_plugin(tmp_path / "site")
    grid = tmp_path / "toy_grid.yaml"
    grid.write_text("name: toy_grid\ncells:\n  - {name: toy, train: [model.generator.name=toy]}\n")
    command = [
        sys.executable, "-m", "drift.cli.ablate", "--grid", str(grid), "--profile", "smoke",
        "--train-scenes", str(drt_cache.root), "--test-scenes", str(scored_cache),
        "--runs", str(tmp_path / "runs"), "--reports", str(tmp_path / "reports"),
        "--no-progress", *[f"--set={o}" for o in TINY],
    ]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True,
                            env=plugin_env(tmp_path / "site"), timeout=600)  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    cell = tmp_path / "runs" / "toy_grid-smoke" / "toy" / "seed_0"
    assert (cell / "summary.json").exists()
    train_run = Path(json.loads((cell / "cell.json").read_text())["train_run"])
    saved = OmegaConf.load(train_run / "config.yaml")
    assert saved.model.generator.name == "toy" and saved.losses.toy.scale == 2.0
    header = (train_run / "metrics.csv").read_text().splitlines()[0].split(",")
    assert any(c.startswith("train/toy") for c in header), header  # the proposal weight's loss
    assert not any(c.startswith("train/drift") for c in header), header
