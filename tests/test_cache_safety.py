"""Reading a scene cache never runs code from it, and damage is named in one line (issue 13).

A cache travels between people and lives on shared file systems, so every test here plays the
person who can write into it: a shard, map or NAVSIM log whose bytes would call ``os.system``
(with the sizes and sha256 in the markers and manifest re-recorded to match, so only the file
format itself stands in the way), a one-bit flip, a manifest of the wrong shape. Each must end in
one ``CacheError`` line, and the marker file the payload would create must never appear.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import pickle
import shlex
import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest

from drift.data.cache import SceneCache
from drift.data.cache_writer import CacheWriter
from drift.data.map import LANE, ROADBLOCK, WALKWAY, Area, Lane, MapLayers, Roadblock
from drift.data.scene import Scene
from drift.errors import CacheError
from tests.conftest import in_process

ROOT = Path(__file__).resolve().parents[1]


class _Payload:
    """Unpickling this calls ``os.system("touch MARKER")``: the attack a pickle allows."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):  # noqa: ANN204
        return (os.system, (f"touch {shlex.quote(str(self.marker))}",))


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _forge(root: Path, rel: str, data: bytes) -> None:
    """Replace ``root/rel`` by ``data`` and re-record its size and sha256 wherever a marker or
    the manifest names the old one, then recompute the manifest's content hash (its rule:
    sha256 over the maps' hashes by name, then each shard's scenes and images hashes)."""
    path = root / rel
    old = _sha(path.read_bytes())
    path.write_bytes(data)

    def fix(obj: object) -> None:
        if isinstance(obj, dict):
            if obj.get("sha256") == old:
                obj["sha256"] = _sha(data)
                if "bytes" in obj:
                    obj["bytes"] = len(data)
            for value in obj.values():
                fix(value)
        elif isinstance(obj, list):
            for value in obj:
                fix(value)

    for marker in root.rglob("*.json"):
        obj = json.loads(marker.read_text())
        fix(obj)
        if marker.name == "manifest.json":
            digest = hashlib.sha256()
            for name in sorted(obj["maps"]):
                digest.update(obj["maps"][name]["sha256"].encode())
            for shard in obj["shards"]:
                digest.update(shard["scenes"]["sha256"].encode())
                digest.update(shard["images"]["sha256"].encode())
            obj["content_hash"] = digest.hexdigest()
        marker.write_text(json.dumps(obj))


def _one_line(result: subprocess.CompletedProcess) -> str:
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2, result.stderr[-3000:]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr[-3000:]
    return lines[0]


def drift_data(*args: str) -> subprocess.CompletedProcess:
    """drift-data ARGS through its main in this process (tests/conftest.py in_process)."""
    return in_process("drift.cli.data", *args)


@pytest.fixture(scope="session")
def small(small_cache: Path) -> Path:
    """10 scenes of bs3d in two shards of 5 (tests/conftest.py, shared with
    tests/test_cache_repair.py)."""
    return small_cache


@pytest.fixture
def cache_copy(small: Path, tmp_path: Path) -> Path:
    shutil.copytree(small, tmp_path / "c")
    return tmp_path / "c"


def _manifest(root: Path) -> dict:
    return json.loads((root / "manifest.json").read_text())


def _scenes_rel(root: Path, index: int = 0) -> str:
    return f"shards/{_manifest(root)['shards'][index]['scenes']['file']}"


# ---- item 1: no code runs ----------------------------------------------------------------------
def test_a_shard_that_would_run_code_is_refused_unrun(cache_copy: Path, tmp_path: Path) -> None:
    marker = tmp_path / "ran"
    _forge(cache_copy, _scenes_rel(cache_copy), pickle.dumps([_Payload(marker)]))
    cache = SceneCache(cache_copy)
    with pytest.raises(CacheError) as err:
        cache.scene(cache.tokens[0])
    assert "\n" not in str(err.value) and "shard_00000" in str(err.value)
    line = _one_line(drift_data("info", str(cache_copy)))
    assert "shard_00000" in line
    assert not marker.exists()


def test_pickled_object_arrays_in_a_shard_are_refused(cache_copy: Path, tmp_path: Path) -> None:
    """A well-formed shard whose one array member is an object array (numpy pickles those)."""
    marker = tmp_path / "ran"
    rel = _scenes_rel(cache_copy)
    original = zipfile.ZipFile(io.BytesIO((cache_copy / rel).read_bytes()))
    buffer = io.BytesIO()
    replaced = False
    with zipfile.ZipFile(buffer, "w") as out:
        for info in original.infolist():
            data = original.read(info)
            array = np.load(io.BytesIO(data), allow_pickle=False)
            if not replaced and array.dtype != np.uint8:
                payload = np.empty(1, dtype=object)
                payload[0] = _Payload(marker)
                member = io.BytesIO()
                np.save(member, payload, allow_pickle=True)
                data, replaced = member.getvalue(), True
            out.writestr(info, data)
    assert replaced
    _forge(cache_copy, rel, buffer.getvalue())
    cache = SceneCache(cache_copy)
    with pytest.raises(CacheError, match="object|pickle") as err:
        cache.scene(cache.tokens[0])
    assert "\n" not in str(err.value)
    assert "object" in _one_line(drift_data("info", str(cache_copy)))
    assert not marker.exists()


def test_a_map_that_would_run_code_is_refused_unrun(cache_copy: Path, tmp_path: Path) -> None:
    marker = tmp_path / "ran"
    name, entry = next(iter(_manifest(cache_copy)["maps"].items()))
    _forge(cache_copy, entry["file"], pickle.dumps(_Payload(marker)))
    cache = SceneCache(cache_copy)
    with pytest.raises(CacheError) as err:
        cache.map(name)
    assert "\n" not in str(err.value) and name in str(err.value)
    assert not marker.exists()


def test_a_navsim_log_that_would_run_code_is_refused_unrun(tmp_path: Path) -> None:
    from drift.data.navsim.logs import load_log
    from drift.data.navsim.pickles import dumps

    marker = tmp_path / "ran"
    path = tmp_path / "log.pkl"
    path.write_bytes(pickle.dumps([{"token": _Payload(marker)}]))
    with pytest.raises(CacheError, match=r"posix\.system|os\.system") as err:
        load_log(path)
    assert "\n" not in str(err.value) and str(path) in str(err.value)
    assert not marker.exists()
    # what real logs hold still loads: NumPy 1.x paths (NAVSIM's), and NumPy 2 protocol 5
    from drift.data.navsim.formats import READ_KEYS

    frame = {k: np.arange(3.0) for k in READ_KEYS}
    frame.update(token=np.str_("a"), timestamp=np.int64(5), traffic_lights=[("1", True)])
    for data in (dumps([frame]), pickle.dumps([frame], protocol=5)):
        path.write_bytes(data)
        (loaded,) = load_log(path)
        assert np.array_equal(loaded["ego_dynamic_state"], np.arange(3.0))
        assert loaded["timestamp"] == 5 and loaded["traffic_lights"] == [("1", True)]


# ---- item 1: damage is one line naming the file ------------------------------------------------
def _flip(path: Path, at: float = 0.6) -> None:
    data = bytearray(path.read_bytes())
    data[int(len(data) * at)] ^= 0x01
    path.write_bytes(bytes(data))


def test_a_one_bit_flip_in_a_shard_is_named_with_the_fix(cache_copy: Path) -> None:
    rel = _scenes_rel(cache_copy)
    _flip(cache_copy / rel)
    cache = SceneCache(cache_copy)
    with pytest.raises(CacheError, match=r"shard_00000.*sha256.*rerun the build") as err:
        cache.scene(cache.tokens[0])
    assert "\n" not in str(err.value)
    assert cache.scene(cache.tokens[-1]).token == cache.tokens[-1]  # shard 1 is fine


def test_a_one_bit_flip_in_images_is_named_with_the_fix(cache_copy: Path) -> None:
    _flip(cache_copy / "shards" / _manifest(cache_copy)["shards"][0]["images"]["file"])
    cache = SceneCache(cache_copy)
    with pytest.raises(CacheError, match=r"shard_00000\.images\.npy.*sha256.*rerun the build"):
        cache.images(cache.tokens[0])


def test_a_one_bit_flip_in_a_map_is_named_with_the_fix(cache_copy: Path) -> None:
    name, entry = next(iter(_manifest(cache_copy)["maps"].items()))
    _flip(cache_copy / entry["file"])
    with pytest.raises(CacheError, match=rf"{name}.*sha256.*rerun the build"):
        SceneCache(cache_copy).map(name)


# ---- item 8 (part): a manifest of the wrong shape ---------------------------------------------
@pytest.mark.parametrize(
    "edit",
    ["list", "string", "no_shards", "no_split", "shards_not_list", "shard_not_object", "no_maps"],
)
def test_a_manifest_of_the_wrong_shape_is_one_line(cache_copy: Path, edit: str) -> None:
    manifest = _manifest(cache_copy)
    bad: object = {
        "list": [manifest],
        "string": "manifest",
        "no_shards": {k: v for k, v in manifest.items() if k != "shards"},
        "no_split": {k: v for k, v in manifest.items() if k != "split"},
        "shards_not_list": {**manifest, "shards": {"0": manifest["shards"][0]}},
        "shard_not_object": {**manifest, "shards": [0, 1]},
        "no_maps": {k: v for k, v in manifest.items() if k != "maps"},
    }[edit]
    (cache_copy / "manifest.json").write_text(json.dumps(bad))
    with pytest.raises(CacheError, match=r"manifest\.json.*rerun the build") as err:
        SceneCache(cache_copy)
    assert "\n" not in str(err.value)
    if edit in ("list", "no_shards"):
        assert "manifest.json" in _one_line(drift_data("info", str(cache_copy)))


def test_the_old_schema_is_refused_with_the_rebuild_hint(cache_copy: Path) -> None:
    manifest = _manifest(cache_copy)
    (cache_copy / "manifest.json").write_text(json.dumps({**manifest, "schema_version": 1}))
    with pytest.raises(CacheError, match=r"schema version 1, this code reads 2; rebuild the cache"):
        SceneCache(cache_copy)


# ---- item 1: the format round-trips exactly ---------------------------------------------------
def _scene(token: str, agents: int, extras: dict) -> Scene:
    rng = np.random.default_rng(int(token[:4], 16))
    return Scene(
        token=token,
        source="synth",
        split="test",
        log_name="log-ü 1",  # non-ASCII survives
        map_name="net",
        timestamp_us=1_700_000_000_000_001,
        predecessor_token="",
        ego_poses=rng.normal(size=(14, 3)),
        ego_velocity=rng.normal(size=(14, 2)).astype(np.float32),
        ego_acceleration=rng.normal(size=(14, 2)).astype(np.float32),
        driving_command=np.eye(4, dtype=np.int8),
        ego_states=rng.normal(size=(66, 7)),
        agent_frame=np.arange(agents, dtype=np.int8),
        agent_track=np.arange(agents, dtype=np.int32),
        agent_type=np.zeros(agents, dtype=np.int8),
        agent_box=rng.normal(size=(agents, 6)),
        agent_velocity=rng.normal(size=(agents, 2)),
        agent_tokens=[f"{i:016x}" for i in range(agents)],
        tl_connector_ids=[] if not agents else ["a", "b"],
        tl_state=np.zeros((66, 0 if not agents else 2), dtype=np.uint8),
        route_roadblock_ids=["1", "2"],
        route_lane_ids=["3"],
        route_centerline=rng.normal(size=(5, 3)),
        extras=extras,
    )


def _assert_same(a: object, b: object, where: str = "") -> None:
    assert type(a) is type(b), (where, type(a), type(b))
    if isinstance(a, np.ndarray):
        assert (a.dtype, a.shape) == (b.dtype, b.shape), where
        assert np.array_equal(a, b, equal_nan=a.dtype.kind in "fc"), where
    elif isinstance(a, dict):
        assert list(a) == list(b), where
        for key in a:
            _assert_same(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, list):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same(x, y, f"{where}[{i}]")
    else:
        assert a == b or (a != a and b != b), where


def test_scenes_and_maps_round_trip_exactly(tmp_path: Path) -> None:
    extras = {
        "pdm_states_v2": np.arange(51 * 11, dtype=np.float64).reshape(51, 11),
        "flags": np.array([True, False]),
        "codes": np.array(["ab", "c"]),
        "empty": np.zeros((0, 3), dtype=np.float32),
        "scalar": np.float32(2.5),
        "nan": np.array([np.nan, np.inf]),
        "pdm_route_lane_ids": ["1", "2"],
        "curation_scores": {"human_pdms": 0.8154702123987417, "cv_pdms": float("nan")},
    }
    scenes = [_scene("aaaa000000000000", 3, extras), _scene("bbbb000000000000", 0, {})]
    lanes = {
        "3": Lane("3", "l_0", LANE, "2", np.random.default_rng(0).normal(size=(4, 2)),
                  np.zeros((2, 2)), 13.89, 3.2, ["9"], [], "", "4"),
    }  # fmt: skip
    roadblocks = {"2": Roadblock("2", "r", ROADBLOCK, np.ones((3, 2)), ["3"], [], ["7"], "")}
    areas = {"1": Area("1", "w", WALKWAY, np.zeros((0, 2)))}
    layers = MapLayers("net", lanes, roadblocks, areas, "+proj=utm +zone=33", (398790.46, 5.5))
    writer = CacheWriter(tmp_path / "c")
    writer.write_map(layers)
    images = np.arange(2 * 4 * 3 * 5 * 3, dtype=np.uint8).reshape(2, 4, 3, 5, 3)
    writer.write_shard(0, scenes, images)
    writer.finalize({"source": "synth", "split": "test", "seed": 0}, 1)
    cache = SceneCache(tmp_path / "c")
    assert cache.verify() == []
    for scene in scenes:
        back = cache.scene(scene.token)
        _assert_same(scene.to_record(), back.to_record(), scene.token)
    assert np.array_equal(cache.images(scenes[1].token), images[1])
    back = cache.map("net")
    assert (back.name, back.crs, back.origin_offset) == ("net", layers.crs, layers.origin_offset)
    for table in ("lanes", "roadblocks", "areas"):
        _assert_same(
            {k: vars(v) for k, v in getattr(layers, table).items()},
            {k: vars(v) for k, v in getattr(back, table).items()},
            table,
        )
    assert back.patch(np.zeros(2)).lanes.keys() == {"3"}
