"""The files of a scene cache: their names, hashes, and the checks each passes before a byte of
it is parsed (shared by the writer, ``drift.data.cache_writer``, and the reader,
``drift.data.cache``; the layout is in ``drift.data.cache``'s docstring).

Trust (ARCHITECTURE.md "Trust boundaries"): caches are shared and copied between people, so
reading one runs nothing from it. Scenes and maps are NumPy arrays + JSON read with
``allow_pickle=False`` (drift.data.records); each file is checked against the sha256 its
manifest records before it is parsed (git's rule: verify what you read), so a one-bit flip is
one line naming the file; file names come from the shard index and the checked map name, never
from a marker, so a manifest cannot point a reader (or a repair) elsewhere.
"""

from __future__ import annotations

import hashlib
import json
import re
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from drift.data.map import MapLayers
from drift.data.records import RecordError, RecordsFile
from drift.data.scene import record_problem
from drift.errors import CacheError

# 2: scenes and maps as drift.data.records (arrays + JSON, no pickle), sha256-checked on read
# 1: pickles, checked by size only
SCHEMA_VERSION = 2
SCENES_EXT = ".scenes.npz"
IMAGES_EXT = ".images.npy"
# map names become file names: letters, digits, '.', '_', '-' (SUMO "DRT", nuPlan
# "us-nv-las-vegas-strip"); no separators, no leading dot
MAP_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
REPAIR = "rerun the build command that made the cache (it rebuilds what fails verification)"


def shard_stem(index: int) -> str:
    return f"shard_{index:05d}"


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    with open(path, "rb") as handle:
        return hashlib.file_digest(handle, "sha256").hexdigest()


def check_map_name(name: object, where: str | Path) -> str:
    """``name`` when it is a safe map name; else a one-line CacheError naming ``where``."""
    if not isinstance(name, str) or not MAP_NAME.fullmatch(name) or ".." in name:
        raise CacheError(f"{where}: {name!r} is not a map name (letters, digits, . _ -); {REPAIR}")
    return name


def content_hash(maps: dict[str, dict], shards: list[dict]) -> str:
    """sha256 over the maps' hashes by name, then each shard's scenes and images hashes."""
    digest = hashlib.sha256()
    for name in sorted(maps):
        digest.update(maps[name]["sha256"].encode())
    for shard in shards:
        digest.update(shard["scenes"]["sha256"].encode())
        digest.update(shard["images"]["sha256"].encode())
    return digest.hexdigest()


def read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise CacheError(f"{path}: missing; {REPAIR}") from None
    except (OSError, ValueError) as exc:
        raise CacheError(f"{path}: unreadable ({type(exc).__name__}: {exc}); {REPAIR}") from None


def is_file_entry(entry: object, name: str) -> bool:
    return (
        isinstance(entry, dict)
        and entry.get("file") == name
        and type(entry.get("bytes")) is int
        and isinstance(entry.get("sha256"), str)
    )


def entry_problem(entry: object, index: int) -> str | None:
    """Why a shard's manifest entry (or marker) is not one for shard ``index``; None if it is."""
    if not isinstance(entry, dict):
        return "not a JSON object"
    stem = shard_stem(index)
    if entry.get("index") != index:
        return f"names shard {entry.get('index')!r}, not {index}"
    count = entry.get("count")
    if type(count) is not int or count < 0:
        return "lacks its count"
    if not is_file_entry(entry.get("scenes"), stem + SCENES_EXT):
        return f"bad scenes entry (needs file {stem + SCENES_EXT}, bytes, sha256)"
    images = entry.get("images")
    if not is_file_entry(images, stem + IMAGES_EXT) or not isinstance(images.get("shape"), list):
        return f"bad images entry (needs file {stem + IMAGES_EXT}, bytes, sha256, shape)"
    if images["shape"][:1] != [count]:
        return f"images shape {images['shape']} for {count} scenes"
    return None


def marker_problem(marker: object, index: int) -> str | None:
    """Why a shard marker is not a consistent one for ``index`` (None when it is)."""
    problem = entry_problem(marker, index)
    if problem is not None:
        return problem
    assert isinstance(marker, dict)
    tokens = marker.get("tokens")
    if not isinstance(tokens, list) or not all(isinstance(t, str) for t in tokens):
        return "lacks its token list"
    if len(tokens) != marker["count"]:
        return f"lists {len(tokens)} tokens for a count of {marker['count']}"
    if len(set(tokens)) != len(tokens):
        seen: set[str] = set()
        twice = next(t for t in tokens if t in seen or seen.add(t))
        return f"lists token {twice} twice (duplicate)"
    maps = marker.get("maps", [])
    if not isinstance(maps, list) or not all(
        isinstance(m, str) and MAP_NAME.fullmatch(m) for m in maps
    ):
        return "bad map list"
    return None


def checked_bytes(path: Path, entry: dict) -> bytes:
    """The file's bytes once its size and sha256 match ``entry``; else one CacheError line."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise CacheError(f"{path}: file missing; {REPAIR}") from None
    except OSError as exc:
        raise CacheError(f"{path}: unreadable ({exc.strerror}); {REPAIR}") from None
    if len(data) != entry["bytes"]:
        raise CacheError(
            f"{path}: truncated or corrupt ({len(data)} bytes, recorded {entry['bytes']}); {REPAIR}"
        )
    if sha256_bytes(data) != entry["sha256"]:
        raise CacheError(f"{path}: sha256 differs from the recorded one (damaged); {REPAIR}")
    return data


def check_file(path: Path, entry: dict) -> None:
    """Size and sha256 of a file, streamed (an images file is memory-mapped, not read, after)."""
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise CacheError(f"{path}: file missing; {REPAIR}") from None
    if size != entry["bytes"]:
        raise CacheError(
            f"{path}: truncated or corrupt ({size} bytes, recorded {entry['bytes']}); {REPAIR}"
        )
    if sha256_file(path) != entry["sha256"]:
        raise CacheError(f"{path}: sha256 differs from the recorded one (damaged); {REPAIR}")


def map_images(path: Path, entry: dict) -> np.ndarray:
    try:
        images = np.load(path, mmap_mode="r", allow_pickle=False)
    except Exception as exc:
        raise CacheError(
            f"{path}: not a uint8 image array ({type(exc).__name__}: {exc}); {REPAIR}"
        ) from None
    if images.dtype != np.uint8 or list(images.shape) != entry["shape"]:
        raise CacheError(
            f"{path}: holds {images.dtype} {list(images.shape)}, recorded uint8 {entry['shape']}; "
            f"{REPAIR}"
        )
    return images


def parse_records(path: Path, data: bytes, kind: str) -> RecordsFile:
    try:
        parsed = RecordsFile(data)
    except RecordError as exc:
        raise CacheError(f"{path}: {exc}; {REPAIR}") from None
    if parsed.header.get("kind") != kind:
        raise CacheError(f"{path}: holds {parsed.header.get('kind')!r}, not {kind}; {REPAIR}")
    return parsed


def scene_records(path: Path, data: bytes, tokens: list[str]) -> list[dict]:
    """The records of a verified scenes file, checked against the marker's tokens."""
    parsed = parse_records(path, data, "scenes")
    if parsed.header.get("tokens") != tokens:
        raise CacheError(f"{path}: holds other scenes than its marker lists; {REPAIR}")
    try:
        records = parsed.records()
    except RecordError as exc:
        raise CacheError(f"{path}: {exc}; {REPAIR}") from None
    if not isinstance(records, list) or len(records) != len(tokens):
        raise CacheError(f"{path}: not a list of {len(tokens)} scene records; {REPAIR}")
    for j, record in enumerate(records):
        problem = record_problem(record)
        if problem is None and record["token"] != tokens[j]:
            problem = f"record {j} is scene {record['token']}, its marker says {tokens[j]}"
        if problem is not None:
            raise CacheError(f"{path}: {problem}; {REPAIR}")
    return records


def shard_problems(root: Path, index: int, marker: object) -> list[str]:
    """Everything that fails in shard ``index`` (its marker, both files, their contents)."""
    where = root / "shards" / f"{shard_stem(index)}.json"
    problem = marker_problem(marker, index)
    if problem is not None:
        return [f"{where}: {problem}"]
    assert isinstance(marker, dict)
    stem = shard_stem(index)
    problems = []
    try:
        path = root / "shards" / (stem + SCENES_EXT)
        records = scene_records(path, checked_bytes(path, marker["scenes"]), marker["tokens"])
        maps = sorted({r["map_name"] for r in records})
        if maps != sorted(marker.get("maps", maps)):
            problems.append(f"{where}: lists maps {marker['maps']}, its scenes use {maps}")
    except CacheError as exc:
        problems.append(str(exc))
    try:
        path = root / "shards" / (stem + IMAGES_EXT)
        check_file(path, marker["images"])
        map_images(path, marker["images"])
    except CacheError as exc:
        problems.append(str(exc))
    return problems


def read_map(path: str, sha256: str, name: str) -> MapLayers:
    """The map at ``path`` once it matches ``sha256``, read and parsed afresh."""
    data = Path(path).read_bytes() if Path(path).is_file() else None
    if data is None:
        raise CacheError(f"{path}: map file missing; {REPAIR}")
    if sha256_bytes(data) != sha256:
        raise CacheError(
            f"{path}: sha256 of map {name} differs from the manifest (damaged); {REPAIR}"
        )
    parsed = parse_records(Path(path), data, "map")
    try:
        layers = MapLayers.from_plain(parsed.records())
    except (RecordError, ValueError) as exc:
        raise CacheError(f"{path}: {exc}; {REPAIR}") from None
    if layers.name != name:
        raise CacheError(f"{path}: holds map {layers.name!r}, not {name!r}; {REPAIR}")
    return layers


@lru_cache(maxsize=16)
def load_map(path: str, sha256: str, name: str) -> MapLayers:
    """``read_map``, remembered per (path, sha256, name): a rebuilt map has another sha256, so a
    remembered one is never stale; 16 covers every network of a synth cache (drift.data.synth.networks
    has 4)."""
    return read_map(path, sha256, name)
