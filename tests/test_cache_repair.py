"""A rerun of the build repairs what fails verification; verify checks more than file hashes
(issue 13 items 6 and 7).

The rule is make's and rsync's: a result counts as done only once it verifies. A rerun of the
same build command checks the finished cache (every file against its sha256, markers against
the shards, the manifest against the markers), rebuilds only what fails and rewrites the
manifest, to the content hash of an undamaged build.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from drift.data.cache import SceneCache
from drift.data.cache_writer import CacheWriter
from drift.errors import CacheError
from tests.conftest import SMALL, build_tiny, in_process

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def small(small_cache: Path) -> tuple[Path, dict]:  # noqa: F811
    """The shared 10-scene cache and its manifest."""
    return small_cache, json.loads((small_cache / "manifest.json").read_text())


@pytest.fixture
def copy(small: tuple[Path, dict], tmp_path: Path) -> Path:
    shutil.copytree(small[0], tmp_path / "c")
    return tmp_path / "c"


def _manifest(root: Path) -> dict:
    return json.loads((root / "manifest.json").read_text())


def _marker(root: Path, index: int) -> Path:
    return root / "shards" / f"shard_{index:05d}.json"


def _edit_json(path: Path, edit) -> None:  # noqa: ANN001
    obj = json.loads(path.read_text())
    edit(obj)
    path.write_text(json.dumps(obj))


def _flip(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) * 3 // 5] ^= 0x01
    path.write_bytes(bytes(data))


def _damage(root: Path, damage: str) -> None:
    manifest = _manifest(root)
    shard = manifest["shards"][1]
    scenes = root / "shards" / shard["scenes"]["file"]
    images = root / "shards" / shard["images"]["file"]
    a_map = root / next(iter(manifest["maps"].values()))["file"]
    if damage == "scenes missing":
        scenes.unlink()
    elif damage == "scenes truncated":
        scenes.write_bytes(scenes.read_bytes()[:100])
    elif damage == "scenes bit flip":
        _flip(scenes)
    elif damage == "images bit flip":
        _flip(images)
    elif damage == "marker tokens cut":
        _edit_json(_marker(root, 1), lambda m: m.update(tokens=m["tokens"][:-1]))
    elif damage == "map missing":
        a_map.unlink()
    elif damage == "map bit flip":
        _flip(a_map)
    elif damage == "manifest count":
        _edit_json(root / "manifest.json", lambda m: m.update(count=999))
    else:
        raise AssertionError(damage)


# each shard case rebuilds shard 1 (about 2.5 s of SUMO); a bit flip of a scenes file is
# test_shard_done_checks_the_sha256's case
DAMAGE = ["scenes missing", "scenes truncated", "images bit flip", "marker tokens cut"]
DAMAGE += ["map missing", "map bit flip", "manifest count"]


@pytest.mark.parametrize("damage", DAMAGE)
def test_a_rerun_of_the_build_repairs_the_cache(
    copy: Path, small: tuple[Path, dict], damage: str
) -> None:
    _damage(copy, damage)
    kept = _marker(copy, 0).stat().st_mtime_ns
    manifest = build_tiny(copy, **SMALL)
    assert manifest["content_hash"] == small[1]["content_hash"]
    assert _manifest(copy) == small[1]
    assert SceneCache(copy).verify() == []
    assert _marker(copy, 0).stat().st_mtime_ns == kept  # the undamaged shard was not rebuilt
    for index in (0, 1):
        assert _marker(copy, index).read_bytes() == _marker(small[0], index).read_bytes()


def test_shard_done_checks_the_sha256(copy: Path) -> None:
    writer = CacheWriter(copy)
    assert writer.shard_done(1)
    _flip(copy / "shards" / _manifest(copy)["shards"][1]["scenes"]["file"])
    assert not CacheWriter(copy).shard_done(1)


# ---- item 7: verify checks the manifest and markers against the shards --------------------------
def _problems(root: Path) -> list[str]:
    try:
        return SceneCache(root).verify()
    except CacheError as exc:
        return [str(exc)]


def _dup(marker: dict) -> None:
    marker["tokens"][1] = marker["tokens"][0]


def _cut_consistently(root: Path) -> None:
    """The marker and the manifest both say 4 scenes (and 4 image stacks); the files hold 5."""

    def cut(marker: dict) -> None:
        marker.update(tokens=marker["tokens"][:-1], count=4)
        marker["images"]["shape"][0] = 4

    _edit_json(_marker(root, 1), cut)

    def edit(m: dict) -> None:
        m["shards"][1]["count"] = 4
        m["shards"][1]["images"]["shape"][0] = 4
        m["count"] -= 1

    _edit_json(root / "manifest.json", edit)


def _other_hash(m: dict) -> None:
    m["content_hash"] = "0" * 64


def _swap_entries(m: dict) -> None:
    m["shards"][0]["scenes"], m["shards"][1]["scenes"] = (
        m["shards"][1]["scenes"],
        m["shards"][0]["scenes"],
    )


@pytest.mark.parametrize(
    ("case", "expect"),
    [
        ("manifest count", r"999"),
        ("marker tokens cut", r"shard_00001\.json"),
        ("marker token duplicated", r"shard_00001\.json.*(duplicate|twice)"),
        ("marker and manifest cut", r"shard_00001"),
        ("content hash", r"content hash"),
        ("manifest entries swapped", r"shard_0000[01]"),
    ],
)
def test_verify_checks_manifest_and_markers_against_the_shards(
    copy: Path, case: str, expect: str
) -> None:
    if case in ("manifest count", "marker tokens cut"):
        _damage(copy, case)
    elif case == "marker token duplicated":
        _edit_json(_marker(copy, 1), _dup)
    elif case == "marker and manifest cut":
        _cut_consistently(copy)
    elif case == "content hash":
        _edit_json(copy / "manifest.json", _other_hash)
    else:
        _edit_json(copy / "manifest.json", _swap_entries)
    problems = _problems(copy)
    assert problems and any(__import__("re").search(expect, p) for p in problems), problems
    if case in ("manifest count", "marker token duplicated"):
        result = in_process("drift.cli.data", "verify", str(copy))  # its main, in this process
        assert result.returncode == 2 and "all files match" not in result.stdout
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr[-2000:]
