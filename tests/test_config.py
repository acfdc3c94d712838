from __future__ import annotations

import subprocess
import sys

import pytest

from drift.config import PROFILES, load_config
from drift.errors import ConfigError


@pytest.mark.parametrize("profile", ["smoke", "cpu"])
def test_profiles_load_and_document_runtime(profile: str) -> None:
    cfg = load_config(profile)
    assert cfg.profile == profile
    assert "Expected" in PROFILES[profile].__doc__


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
    result = subprocess.run(
        [sys.executable, "-m", "drift.cli.data", *args], capture_output=True, text=True
    )
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "out" / "manifest.json").exists()
