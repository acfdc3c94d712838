"""End-to-end: the drift-data console script on a small real build.

Each command runs through drift-data's main in this process (exit code, stdout and stderr as
the console script gives them; tests/test_faults.py and tests/test_signals.py run drift-data as
a process, kill it and check what it leaves). The build keeps --workers 2: a real pool."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from tests.conftest import in_process

# pytest-xdist (pyproject.toml): the module on one worker, its build is made once
pytestmark = pytest.mark.xdist_group("test_cli")

SMALL = [
    "--profile", "smoke",
    "--set", "data.synth.networks=[bs3d]",
    "--set", "data.synth.shard_size=8",
    "--set", "data.synth.sim_duration_s=100",
    "--set", "data.synth.warmup_s=30",
]  # fmt: skip


def drift_data(*args: str) -> subprocess.CompletedProcess:
    return in_process("drift.cli.data", *args)


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "test"
    result = drift_data(
        "build", "--split", "test", "--scenes", "16", "--out", str(out), "--workers", "2", *SMALL
    )
    assert result.returncode == 0, result.stderr
    assert "16 scenes, content hash" in result.stdout
    return out


def test_build_info_show_verify(built: Path) -> None:
    info = drift_data("info", str(built))
    assert info.returncode == 0, info.stderr
    for needle in ("16 scenes", "driving command:", "straight", "ego speed", "content hash"):
        assert needle in info.stdout
    png = built.parent / "scene.png"
    show = drift_data("show", str(built), "--out", str(png))
    assert show.returncode == 0, show.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    verify = drift_data("verify", str(built))
    assert verify.returncode == 0 and "all files match" in verify.stdout


def test_rerun_of_a_finished_build_is_a_no_op(built: Path) -> None:
    before = (built / "manifest.json").read_bytes()
    result = drift_data("build", "--split", "test", "--scenes", "16", "--out", str(built), *SMALL)
    assert result.returncode == 0, result.stderr
    assert (built / "manifest.json").read_bytes() == before


def test_show_unknown_token_exit_2(built: Path, tmp_path: Path) -> None:
    result = drift_data(
        "show", str(built), "--token", "ffffffffffffffff", "--out", str(tmp_path / "x.png")
    )
    assert result.returncode == 2
    assert result.stderr.startswith("error: ") and "ffffffffffffffff" in result.stderr
    assert not (tmp_path / "x.png").exists()


def test_verify_reports_a_damaged_shard(built: Path, tmp_path: Path) -> None:
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(built, copy)
    shard = copy / "shards" / "shard_00001.scenes.npz"
    shard.write_bytes(shard.read_bytes()[:-10] + b"0123456789")
    result = drift_data("verify", str(copy))
    assert result.returncode == 2 and "shard_00001.scenes.npz" in result.stderr
