"""drift.model.checkpoint.load_planner: the one loader of a trained planner (issue 14 item 1).

It builds the model the run's config describes with runtime overrides applied, loads the final
weights strictly, returns it in eval mode, and never imports Lightning (drift-predict starts
fast); a run directory written before the α groups were architecture arguments still loads.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from drift.errors import DriftError
from drift.model.checkpoint import load_planner


def test_load_planner_loads_the_final_weights_strictly_in_eval_mode(tiny_run: Path) -> None:
    cfg, model, pca = load_planner(tiny_run, None)
    assert not model.training
    state = torch.load(tiny_run / "checkpoints" / "model.pt", weights_only=True)
    assert set(model.state_dict()) == set(state)
    for name, tensor in model.state_dict().items():
        assert torch.equal(tensor, state[name]), name
    assert pca.components.shape[0] == int(cfg.model.latent_dim)


def test_load_planner_applies_runtime_overrides_without_rebuilding(tiny_run: Path) -> None:
    loaded = load_planner(tiny_run, ["model.inference.alphas=[0.2]", "model.inference.counts=[5]"])
    assert list(loaded.cfg.model.inference.counts) == [5]
    alpha = loaded.model.proposal_alpha(3)
    assert alpha.shape == (3, 5) and torch.all(alpha == 0.2)
    # the Aggregation Head keeps the α groups it was trained with (an architecture argument)
    trained = load_planner(tiny_run).model.aggregator.group_alphas
    assert torch.equal(loaded.model.aggregator.group_alphas, trained)


def test_load_planner_refuses_weights_that_do_not_fit(tiny_run: Path, tmp_path: Path) -> None:
    damaged = tmp_path / "run"
    shutil.copytree(tiny_run, damaged)
    weights = damaged / "checkpoints" / "model.pt"
    state = torch.load(weights, weights_only=True)
    state["generator.extra"] = torch.zeros(1)
    torch.save(state, weights)
    with pytest.raises(DriftError, match="parameter generator.extra: in the checkpoint but not"):
        load_planner(damaged)
    with pytest.raises(DriftError, match="the weights do not match the model its config builds"):
        load_planner(tiny_run, ["model.dim=24"])


def test_load_planner_imports_no_lightning(tiny_run: Path) -> None:
    code = (
        "import sys\nfrom drift.model.checkpoint import load_planner\n"
        f"load_planner({str(tiny_run)!r})\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('lightning', 'pytorch_lightning')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_a_run_directory_from_before_alpha_groups_loads_and_predicts_the_same(
    tiny_run: Path, drt_cache, tmp_path: Path
) -> None:
    """An old config.yaml has no model.alpha_groups (the α groups came from model.inference):
    it is read with the trained inference set as its groups and predicts byte for byte alike;
    (drift/config.py upgrade() copies it; hash_form() leaves it out where it equals
    model.inference, so the run's config hash is unchanged and a grid finds its cells)."""
    import yaml
    from omegaconf import OmegaConf

    from drift.config import hash_form
    from drift.experiments.predict import predict_checkpoint
    from drift.train.rundir import load_run_config

    old = tmp_path / "old"
    shutil.copytree(tiny_run, old)
    data = yaml.safe_load((old / "config.yaml").read_text())
    assert data["model"].pop("alpha_groups") == data["model"]["inference"]
    (old / "config.yaml").write_text(yaml.safe_dump(data))
    upgraded = load_run_config(old)
    assert OmegaConf.to_container(upgraded.model.alpha_groups) == data["model"]["inference"]
    new_form = hash_form(OmegaConf.to_container(load_run_config(tiny_run), resolve=True))
    assert "alpha_groups" not in new_form["model"]
    for run in (tiny_run, old):
        predict_checkpoint(run, drt_cache.root, tmp_path / f"{run.name}.npz", progress=False)
    assert (tmp_path / "old.npz").read_bytes() == (tmp_path / f"{tiny_run.name}.npz").read_bytes()
