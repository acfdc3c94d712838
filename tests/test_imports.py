"""Commands stay light until their work starts (issue 15 goal 5): what each path imports,
checked in a fresh interpreter (``sys.modules``). Not timed: the seconds are printed by
``drift-bench startup``; here a heavy import that comes back before parsing, before a one-line
refusal, or on the inference path fails whatever the machine's speed.

- importing a CLI module and building its parser (what --help does) loads none of torch,
  Lightning, transformers, Optuna, matplotlib;
- each command's first cheap call of ``drift-bench startup`` (a missing cache, run, grid,
  study or profile) is refused with exit 2 before torch, Lightning, transformers or
  matplotlib is imported;
- drift-predict on a trained run (drift.model.checkpoint, drift.model.build) imports torch but
  never Lightning.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from drift.experiments.bench.startup import CASES, prepare_scratch

REPO = Path(__file__).resolve().parents[1]
PARSE_HEAVY = ("torch", "lightning", "pytorch_lightning", "transformers", "optuna", "matplotlib")
# a refusal may read an Optuna journal path (drift-sweep), never load the seconds-heavy ones
REFUSE_HEAVY = ("torch", "lightning", "pytorch_lightning", "transformers", "matplotlib")
TRAINING = ("lightning", "pytorch_lightning")
CLI_MODULES = ("ablate", "bench", "data", "eval", "predict", "report", "sweep", "train")

LOADED = (
    "import json, sys\n"
    "print(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}} & set({names!r}))))\n"
)


def loaded_after(code: str, names: tuple[str, ...], cwd: Path = REPO) -> list[str]:
    """The packages of ``names`` a fresh interpreter holds after running ``code``."""
    done = subprocess.run(
        [sys.executable, "-c", code + "\n" + LOADED.format(names=names)],
        capture_output=True, text=True, timeout=300, cwd=cwd,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("module", CLI_MODULES)
def test_building_the_parser_imports_nothing_heavy(module: str) -> None:
    code = (
        f"from drift.cli import {module} as cli\n"
        "cli.build_parser().format_help()\n"
        "getattr(cli, 'build_golden_parser', cli.build_parser)().format_help()\n"
    )
    assert loaded_after(code, PARSE_HEAVY) == []


def test_every_console_script_has_a_startup_case() -> None:
    """drift-bench startup times every script of pyproject.toml, each from its own module."""
    import tomllib

    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    cases = {c.command: c.module for c in CASES}
    assert set(cases) == set(scripts)
    for command, target in scripts.items():
        assert target == f"{cases[command]}:entry", command


LIGHT = [c for c in CASES if c.before_torch]


@pytest.mark.parametrize(
    "case", LIGHT, ids=[" ".join([c.command, *c.call[:2]]).replace("{tmp}/", "") for c in LIGHT]
)
def test_a_first_mistake_is_refused_before_heavy_imports(case, tmp_path: Path) -> None:
    prepare_scratch(tmp_path)
    argv = [a.format(tmp=tmp_path) for a in case.call]
    code = (
        "import importlib, sys\n"
        "from drift.cli import run\n"
        f"cli = importlib.import_module({case.module!r})\n"
        f"code = run(cli.main, {argv!r})\n"
        f"assert code == {case.expect}, code\n"
    )
    assert loaded_after(code, REFUSE_HEAVY, cwd=tmp_path) == []


def test_predicting_with_a_trained_run_never_imports_lightning(tiny_cache, tmp_path: Path) -> None:
    """A run directory as drift-train leaves it (config.yaml, pca.npz, checkpoints/model.pt;
    untrained weights suffice) predicted by drift-predict's own main: torch, not Lightning."""
    run_dir, out = tmp_path / "run", tmp_path / "p.npz"
    code = (
        "import numpy as np, torch\n"
        "from pathlib import Path\n"
        "from omegaconf import OmegaConf\n"
        "from drift.cli import predict, run\n"
        "from drift.config import load_config\n"
        "from drift.model.anchors import ANCHORS_FILE, anchors_count, fit_anchors, save_anchors\n"
        "from drift.model.build import build_model\n"
        "from drift.model.checkpoint import MODEL_FILE\n"
        "from drift.model.pca import TrajectoryPCA\n"
        f"root = Path({str(run_dir)!r})\n"
        "cfg = load_config('smoke')\n"
        "paths = np.cumsum(np.random.default_rng(0).normal(1.0, 0.3, (64, 8, 2)), axis=1)\n"
        "pca = TrajectoryPCA.fit(paths, int(cfg.model.latent_dim))\n"
        "count = anchors_count(cfg)\n"
        "anchors = None if count is None else fit_anchors(paths, count, 0)\n"
        "(root / 'checkpoints').mkdir(parents=True)\n"
        "(root / 'config.yaml').write_text(OmegaConf.to_yaml(cfg, resolve=True))\n"
        "pca.save(root / 'pca.npz')\n"
        "if anchors is not None:\n"
        "    save_anchors(root / ANCHORS_FILE, anchors)\n"
        "torch.save(build_model(cfg, pca, anchors).state_dict(), root / MODEL_FILE)\n"
        f"argv = ['--checkpoint', str(root), '--scenes', {str(tiny_cache.root)!r}, "
        f"'--out', {str(out)!r}, '--no-progress']\n"
        "assert run(predict.main, argv) == 0\n"
    )
    assert loaded_after(code, TRAINING) == []
    assert out.exists()
