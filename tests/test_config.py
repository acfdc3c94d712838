from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from drift.config import PROFILES, load_config, to_yaml
from drift.errors import ConfigError
from tests.conftest import in_process


@pytest.mark.parametrize("profile", sorted(PROFILES))
def test_profiles_load_and_document_runtime(profile: str) -> None:
    """Each profile's docstring states an expected runtime on named hardware (ARCHITECTURE
    "Profiles"), and load_config gives exactly the profile's values (nothing dropped or reset)."""
    doc = " ".join(PROFILES[profile].__doc__.split())
    expected = doc[doc.index("Expected") :]
    assert re.search(r"\d+(\.\d+)? ?(s|ms|minutes?|hours?)\b", expected), expected
    assert re.search(r"CPU|GPU|RTX|cores", expected), expected
    cfg = load_config(profile)
    built = OmegaConf.to_container(OmegaConf.structured(PROFILES[profile]()), resolve=True)
    assert OmegaConf.to_container(cfg, resolve=True) == built
    assert cfg.profile == profile


def test_smoke_is_smaller_than_cpu() -> None:
    """The smoke profile is what CI can run: fewer scenes, a narrower model, fewer epochs."""
    smoke, cpu = load_config("smoke"), load_config("cpu")
    assert sum(s.scenes for s in smoke.data.splits) < sum(s.scenes for s in cpu.data.splits) / 10
    assert smoke.model.dim < cpu.model.dim and smoke.data.image_width < cpu.data.image_width
    assert smoke.train.stage2_epochs < cpu.train.stage2_epochs


def _old_run_config(cfg) -> str:  # noqa: ANN001
    """config.yaml as drift-train wrote it before issue 14: the stage-weight key "drift"."""
    text = to_yaml(cfg)
    assert text.count("    proposal: ") == 2  # one per stage
    return text.replace("    proposal: ", "    drift: ")


def test_old_run_config_loads_with_the_proposal_key(tmp_path) -> None:  # noqa: ANN001
    """A run directory written before the rename loads to the same resolved config (so the same
    model and predictions), and its config hash, the key of grid cells and shared training
    runs, is unchanged: an old grid's cells are found, not refused as another config."""
    from drift.experiments.runs import config_hash
    from drift.train.rundir import load_run_config

    cfg = load_config("smoke", ["model.generator.name=diffusion", "losses.road.enabled=false"])
    (tmp_path / "config.yaml").write_text(_old_run_config(cfg))
    loaded = load_run_config(tmp_path)
    assert to_yaml(loaded) == to_yaml(cfg)
    assert dict(loaded.losses.stage2_weights) == {"trajectory": 1.0, "proposal": 0.1, "road": 0.2}
    old = OmegaConf.to_container(OmegaConf.create(_old_run_config(cfg)))
    assert config_hash(OmegaConf.create(old)) == config_hash(cfg)
    # what drift gave before issue 14 (commit 3831aaa) was 9bcebbe23111: a schema change that
    # changes it makes every grid cell (cell.json) a "different config" and orphans
    # runs/_train/<hash>/. Changed once on purpose since: issue 18's data.synth.baseline_spacing_m
    # (dense map baselines) changes the scenes, so runs trained on the old maps are another config
    assert config_hash(load_config("smoke")) == "8e3c59f456d0"


def test_a_stage_weight_names_proposal_or_a_loss() -> None:
    """Any loss may get a weight; an unknown name, or the old key "drift" beside `proposal` for
    the drift generator (its proposal loss weighted twice), is one line."""
    cfg = load_config("smoke", ["losses.stage1_weights.road=0.5"])
    assert dict(cfg.losses.stage1_weights) == {"proposal": 1.0, "road": 0.5}
    with pytest.raises(ConfigError, match="no loss 'drfit'.*'proposal'.*trajectory, drift"):
        load_config("smoke", ["losses.stage1_weights.drfit=1.0"])
    with pytest.raises(
        ConfigError, match="stage2_weights weights loss 'drift' twice.*called 'drift' before"
    ):
        load_config("smoke", ["losses.stage2_weights.drift=0.3"])
    # the drift loss weighted as itself and as the drift generator's proposal loss: twice
    with pytest.raises(ConfigError, match="weights loss 'drift' twice"):
        load_config("smoke", ["losses.stage1_weights={proposal: 1.0, drift: 1.0}"])
    # for another generator the drift loss may be weighted by name (it is not its proposal loss)
    cfg = load_config(
        "smoke",
        ["model.generator.name=diffusion", "losses.stage1_weights={proposal: 1.0, drift: 0.5}"],
    )
    assert dict(cfg.losses.stage1_weights) == {"proposal": 1.0, "drift": 0.5}


def test_drift_config_names_no_component_and_each_loss_default_once() -> None:
    """drift/config.py asks the LOSSES registry for the loss sections: it imports nothing from
    components/, and each loss default lives in its loss's config dataclass only."""
    import ast
    from pathlib import Path

    from drift.registry import LOSSES

    source = (Path(__file__).resolve().parents[1] / "drift" / "config.py").read_text()
    imported = [
        node.module if isinstance(node, ast.ImportFrom) else alias.name
        for node in ast.walk(ast.parse(source))
        if isinstance(node, (ast.Import, ast.ImportFrom))
        for alias in node.names
    ]
    assert not [m for m in imported if m and m.split(".")[0] == "components"], imported
    for name, config in LOSSES.configs().items():
        assert LOSSES.get(name).__module__ == config.__module__, name  # declared with its loss
        for field in dataclasses.fields(config):
            assert f"{field.name}: " not in source or field.name == "enabled", (name, field.name)


def test_paper_profile_reads_navsim_and_says_what_is_missing(tmp_path, monkeypatch) -> None:  # noqa: ANN001
    from drift.experiments.splits import ensure_splits

    for name in ("OPENSCENE_DATA_ROOT", "NUPLAN_MAPS_ROOT", "NAVSIM_DEVKIT_ROOT"):
        monkeypatch.delenv(name, raising=False)
    cfg = load_config("paper")
    assert cfg.data.source == "navsim" and "Expected" in PROFILES["paper"].__doc__
    assert [s.split for s in cfg.data.splits] == ["navtrain", "navtest"]
    with pytest.raises(ConfigError.__mro__[1], match="data.navsim.openscene_root is not set"):
        ensure_splits(cfg, tmp_path, progress=False)
    # a user's own split gets its filter by --set (the map is open)
    cfg = load_config("paper", ["data.navsim.filters.mysplit=/x/mysplit.yaml"])
    assert cfg.data.navsim.filters.mysplit == "/x/mysplit.yaml"


def test_override_is_typed_and_applied() -> None:
    cfg = load_config("cpu", ["data.image_width=320", "data.synth.networks=[DRT,bs3d]"])
    assert cfg.data.image_width == 320
    assert list(cfg.data.synth.networks) == ["DRT", "bs3d"]


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("data.nope=1", "bad override 'data.nope=1'"),
        ("data.image_width=wide", "bad override 'data.image_width=wide'"),
        ("data.source=carla", "unknown source 'carla'.*valid sources: navsim, synth"),
        (
            "data.synth.networks=[Atlantis]",
            "unknown network 'Atlantis'.*valid networks: A10KW, DRT, bs3d, fkk_in",
        ),
        ("data.image_width", "not of the form key=value"),
        ("data.image_width=100", "multiple of 16"),
        ("data.splits.0.scenes=2000", "Cannot merge incompatible container types; set the whole"),
    ],
)
def test_bad_config_fails_with_one_line(override: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message) as info:
        load_config("cpu", [override])
    assert "\n" not in str(info.value)


def test_unknown_profile() -> None:
    with pytest.raises(ConfigError, match="valid profiles: cpu, paper, smoke"):
        load_config("huge")


@pytest.mark.parametrize(
    "args",
    [
        ["build", "--split", "test", "--scenes", "5", "--out", "OUT", "--set", "data.nope=1"],
        ["build", "--source", "carla", "--split", "test", "--scenes", "5", "--out", "OUT"],
        [
            "build",
            "--split",
            "test",
            "--scenes",
            "5",
            "--out",
            "OUT",
            "--set",
            "data.synth.networks=[Atlantis]",
        ],
        ["build", "--split", "holdout", "--scenes", "5", "--out", "OUT"],
        ["info", "MISSING"],
    ],
)
def test_cli_bad_input_exit_2_one_line_no_traceback(args: list[str], tmp_path) -> None:  # noqa: ANN001
    args = [
        a.replace("OUT", str(tmp_path / "out")).replace("MISSING", str(tmp_path / "none"))
        for a in args
    ]
    result = in_process("drift.cli.data", *args)  # drift-data's main in this process
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "out" / "manifest.json").exists()


def test_config_pickles_with_its_assembled_schema() -> None:
    """The schema class is built from the registries at run time; a config still pickles (spawn
    workers, ddp_spawn) because drift.config names it (Schema, SchemaLosses)."""
    import pickle

    cfg = load_config("smoke", ["losses.drift.kernel=laplace"])
    again = pickle.loads(pickle.dumps(cfg))
    assert to_yaml(again) == to_yaml(cfg)
    assert OmegaConf.get_type(again.losses).__qualname__ == "SchemaLosses"
    with pytest.raises(ConfigError, match=r"^losses.drift.kernel='cosine'; valid: rbf, laplace$"):
        load_config("smoke", ["losses.drift.kernel=cosine"])


def test_a_run_directory_from_before_a_new_loss_section_resumes(tmp_path: Path) -> None:
    """config.yaml written before losses.bev_semantic existed is the same config (hash_form);
    a changed value is still refused (drift/train/rundir.py check_run_dir)."""
    import yaml
    from omegaconf import OmegaConf

    from drift.config import load_config
    from drift.errors import DriftError
    from drift.train.rundir import check_run_dir

    cfg = load_config("smoke")
    old = yaml.safe_load(OmegaConf.to_yaml(cfg, resolve=True))
    del old["losses"]["bev_semantic"]  # what the code before the loss wrote
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(old))
    check_run_dir(tmp_path, cfg)  # accepted: resumes
    old["train"]["lr"] = 0.5
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(old))
    with pytest.raises(DriftError, match="different config"):
        check_run_dir(tmp_path, cfg)
