from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from drift.data.cache import SceneCache
from drift.data.cache_writer import CacheWriter
from drift.data.scene import scene_token
from drift.errors import CacheError, DriftError
from tests.conftest import SMALL, build_tiny


def test_tokens_are_16_hex_and_stable() -> None:
    token = scene_token("synth", "test", 0, 7)
    assert re.fullmatch(r"[0-9a-f]{16}", token), token
    # stable across processes and versions: the value recorded when the scheme was written (a
    # change would give every cache new tokens, and every stored prediction file would mismatch)
    assert token == "cfa8d7516fe2f2e9"
    assert scene_token("synth", "test", 0, 8) != token
    assert (
        len(
            {
                scene_token("synth", s, seed, i)
                for s in ("train", "test")
                for seed in (0, 1)
                for i in range(50)
            }
        )
        == 200
    )


def test_cache_roundtrip_and_memory_mapped_images(tiny_cache: SceneCache) -> None:
    assert len(tiny_cache) == 20
    assert tiny_cache.manifest["split"] == "test"
    token = tiny_cache.tokens[5]
    scene = tiny_cache.scene(token)
    assert scene.token == token
    frames = tiny_cache.images(token)
    assert isinstance(frames.base, np.memmap) or isinstance(frames, np.memmap)
    assert frames.shape == (4, 36, 64, 3) and frames.dtype == np.uint8
    assert frames.std() > 5  # a rendered picture, not a blank
    assert tiny_cache.verify() == []


def test_a_reader_holds_a_bounded_number_of_shards(tiny_cache: SceneCache) -> None:
    cache = SceneCache(tiny_cache.root, max_shards_in_memory=1, max_open_image_files=1)
    assert cache.shard_indices == [0, 1]
    seen = []
    for scene in cache:  # the whole cache, never more than one shard's records held
        seen.append(scene.token)
        assert len(cache.shards_in_memory) <= 1
    assert seen == tiny_cache.tokens
    first, last = tiny_cache.tokens[0], tiny_cache.tokens[-1]
    kept = cache.images(first)
    cache.images(last)  # maps shard 1, unmapping shard 0: a view handed out stays valid
    assert cache.open_image_files == [1]
    assert np.array_equal(kept, tiny_cache.images(first))
    assert np.array_equal(cache.images(first), tiny_cache.images(first))
    cache.release()
    assert cache.shards_in_memory == [] and cache.open_image_files == []
    with pytest.raises(ValueError):
        SceneCache(tiny_cache.root, max_shards_in_memory=0)


def test_iter_shards_walks_shard_by_shard_and_releases(tiny_cache: SceneCache) -> None:
    cache = SceneCache(tiny_cache.root)
    walked = []
    for index, scenes in cache.iter_shards():
        assert cache.shards_in_memory == [index]  # the one being read, no other
        assert [s.token for s in scenes] == cache.shard_tokens(index)
        walked += [s.token for s in scenes]
    assert walked == cache.tokens and cache.shards_in_memory == []
    cache.scene(cache.tokens[0])  # a shard loaded before a walk stays loaded after it
    list(cache.iter_shards())
    assert cache.shards_in_memory == [0]
    cache.release(0)
    assert cache.shards_in_memory == []
    streamed = [s.token for s in cache.stream(reversed(cache.tokens))]
    assert streamed == cache.tokens[::-1]
    with pytest.raises(CacheError, match="no shard 7"):
        cache.shard_tokens(7)


def test_no_module_reaches_into_a_scene_cache() -> None:
    """SceneCache's state is its own: others use shard_scenes / iter_shards / stream / release."""
    root = Path(__file__).resolve().parents[1]
    private = re.compile(
        r"\.(_records|_images|_shard_cache|_image_cache|_location|_order|_tokens)\b"
    )
    offenders = []
    for folder in ("drift", "components", "tests"):
        for path in sorted((root / folder).rglob("*.py")):
            if path == root / "drift" / "data" / "cache.py" or path == Path(__file__).resolve():
                continue
            for number, line in enumerate(path.read_text().splitlines(), 1):
                if private.search(line):
                    offenders.append(f"{path.relative_to(root)}:{number}: {line.strip()}")
    assert offenders == []


def test_same_request_twice_gives_the_same_content_hash(
    tmp_path: Path, tiny_cache: SceneCache
) -> None:
    manifest = build_tiny(tmp_path / "again", workers=2)
    assert (
        manifest["content_hash"] == tiny_cache.content_hash
    )  # and independent of the worker count


def test_other_seed_other_content(tmp_path: Path, tiny_cache: SceneCache) -> None:
    manifest = build_tiny(tmp_path / "seed1", count=10, seed=1)
    assert manifest["content_hash"] != tiny_cache.content_hash
    assert not set(SceneCache(tmp_path / "seed1").tokens) & set(tiny_cache.tokens)


def _copy(cache: Path, tmp_path: Path) -> Path:
    """A private copy of a session cache (tests/conftest.py), for a test that damages it."""
    shutil.copytree(cache, tmp_path / "c")
    return tmp_path / "c"


def test_rebuild_into_a_dir_of_another_request_is_refused(
    tmp_path: Path, small_cache: Path
) -> None:
    _copy(small_cache, tmp_path)  # built by build_tiny(**SMALL)
    before = (tmp_path / "c" / "manifest.json").read_bytes()
    with pytest.raises(DriftError, match="holds a build of another request"):
        build_tiny(tmp_path / "c", **SMALL, seed=3)
    assert (tmp_path / "c" / "manifest.json").read_bytes() == before


def test_build_records_the_sumo_version(tmp_path: Path, small_cache: Path) -> None:
    """build.json and the manifest name the SUMO that simulated; a build.json from before the
    key resumes as the same request, a build of another SUMO version is refused untouched."""
    from drift.data.synth.simulate import sumo_version

    request = json.loads((small_cache / "build.json").read_text())
    assert request["software"] == {"sumo": sumo_version()}
    assert SceneCache(small_cache).manifest["software"] == {"sumo": sumo_version()}
    assert sumo_version()[0].isdigit()  # "1.28.0", not libsumo's "SUMO 1.28.0"
    out = _copy(small_cache, tmp_path)
    del request["software"]
    (out / "build.json").write_text(json.dumps(request))
    assert build_tiny(out, **SMALL)["content_hash"] == SceneCache(small_cache).content_hash
    request["software"] = {"sumo": "0.0.1"}
    (out / "build.json").write_text(json.dumps(request))
    before = (out / "manifest.json").read_bytes()
    with pytest.raises(DriftError, match=r"software: \{'sumo': '0\.0\.1'\}"):
        build_tiny(out, **SMALL)
    assert (out / "manifest.json").read_bytes() == before


def _damage(path: Path, mode: str) -> None:
    data = path.read_bytes()
    path.write_bytes(
        data[: len(data) // 2] if mode == "truncate" else data[:50] + b"\x00" * (len(data) - 50)
    )


@pytest.mark.parametrize("mode", ["truncate", "garbage"])
def test_corrupt_scene_shard_is_reported_by_file_name(
    tmp_path: Path, mode: str, small_cache: Path
) -> None:
    _copy(small_cache, tmp_path)
    shard = tmp_path / "c" / "shards" / "shard_00000.scenes.npz"
    _damage(shard, mode)
    cache = SceneCache(tmp_path / "c")
    with pytest.raises(CacheError, match=r"shard_00000\.scenes\.npz.*(truncated|sha256)"):
        cache.scene(cache.tokens[0])
    assert any("shard_00000.scenes.npz" in p for p in cache.verify())


def test_corrupt_image_shard_is_reported_by_file_name(tmp_path: Path, small_cache: Path) -> None:
    _copy(small_cache, tmp_path)
    _damage(tmp_path / "c" / "shards" / "shard_00000.images.npy", "truncate")
    cache = SceneCache(tmp_path / "c")
    with pytest.raises(CacheError, match=r"shard_00000\.images\.npy.*truncated"):
        cache.images(cache.tokens[0])


def test_missing_manifest_says_resume(tmp_path: Path) -> None:
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "build.json").write_text("{}")
    with pytest.raises(CacheError, match="interrupted: rerun it to resume"):
        SceneCache(tmp_path / "c")


def test_failed_write_leaves_no_partial_shard(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    writer = CacheWriter(tmp_path / "c")

    def disk_full(*args, **kwargs):  # noqa: ANN002, ANN003
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", disk_full)
    with pytest.raises(DriftError, match="disk full"):
        writer.write_shard(0, [], np.zeros((0, 4, 9, 16, 3), np.uint8))
    assert list((tmp_path / "c" / "shards").iterdir()) == []
    assert not writer.shard_done(0)


def test_killed_build_resumes_to_identical_content(tmp_path: Path, small_cache: Path) -> None:
    """kill -9 a real build after its first shard, rerun it: same content as an uninterrupted build."""
    out = tmp_path / "killed"
    root = str(Path(__file__).parents[1])
    code = (
        f"import sys; sys.path.insert(0, {root!r})\n"
        "from tests.conftest import SMALL, build_tiny\n"
        f"build_tiny(__import__('pathlib').Path({str(out)!r}), **SMALL)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code])
    marker = out / "shards" / "shard_00000.json"
    deadline = time.time() + 120
    while not marker.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert marker.exists() and not (out / "manifest.json").exists()
    first = json.loads(marker.read_text())
    manifest = build_tiny(out, **SMALL)
    assert manifest["content_hash"] == SceneCache(small_cache).content_hash
    assert json.loads(marker.read_text()) == first  # the finished shard was kept, not rebuilt
    assert not list(out.rglob(".*.tmp-*"))
