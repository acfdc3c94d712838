"""Scene cache on disk: ``manifest.json`` + shards + one map per network.

Layout of a cache directory::

    build.json                      the build request (source, split, seed, count, config)
    maps/<map_name>.npz             MapLayers of each network (NAVSIM keeps one GPKG per location)
    maps/<map_name>.json            its marker: file, bytes, sha256
    shards/shard_00000.scenes.npz   the shard's Scene records (drift.data.records)
    shards/shard_00000.images.npy   (n, 4, H, W, 3) uint8 camera frames, memory-mapped on read
    shards/shard_00000.json         commit marker: count, tokens, maps, bytes and sha256 of both
    manifest.json                   written last: source, split, seed, count, schema, content hash

Every file is written atomically (temp + rename); a shard counts only once its marker exists and
its files verify, so an interrupted or damaged build resumes at the shards that fail.

Trust (ARCHITECTURE.md "Trust boundaries"): caches are shared and copied between people, so
reading one runs nothing from it. Scenes and maps are NumPy arrays + JSON read with
``allow_pickle=False`` (drift.data.records); each file is checked against the sha256 its
manifest records before a byte of it is parsed (git's rule: verify what you read), so a one-bit
flip is one line naming the file; file names come from the shard index and the checked map
name, never from a marker, so a manifest cannot point a reader (or a repair) elsewhere.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Iterator
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from drift.data.atomic import atomic_write_bytes, atomic_write_json, atomic_write_with
from drift.data.map import MapLayers
from drift.data.records import RecordError, RecordsFile, pack
from drift.data.scene import Scene, record_problem
from drift.errors import CacheError

# 2: scenes and maps as drift.data.records (arrays + JSON, no pickle), sha256-checked on read
# 1: pickles, checked by size only
SCHEMA_VERSION = 2
SCENES_EXT = ".scenes.npz"
IMAGES_EXT = ".images.npy"
# map names become file names: letters, digits, '.', '_', '-' (SUMO "DRT", nuPlan
# "us-nv-las-vegas-strip"); no separators, no leading dot
_MAP_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
REPAIR = "rerun the build command that made the cache (it rebuilds what fails verification)"


def shard_stem(index: int) -> str:
    return f"shard_{index:05d}"


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _sha256_file(path: Path) -> str:
    with open(path, "rb") as handle:
        return hashlib.file_digest(handle, "sha256").hexdigest()


def check_map_name(name: object, where: str | Path) -> str:
    """``name`` when it is a safe map name; else a one-line CacheError naming ``where``."""
    if not isinstance(name, str) or not _MAP_NAME.fullmatch(name) or ".." in name:
        raise CacheError(f"{where}: {name!r} is not a map name (letters, digits, . _ -); {REPAIR}")
    return name


def _content_hash(maps: dict[str, dict], shards: list[dict]) -> str:
    """sha256 over the maps' hashes by name, then each shard's scenes and images hashes."""
    digest = hashlib.sha256()
    for name in sorted(maps):
        digest.update(maps[name]["sha256"].encode())
    for shard in shards:
        digest.update(shard["scenes"]["sha256"].encode())
        digest.update(shard["images"]["sha256"].encode())
    return digest.hexdigest()


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise CacheError(f"{path}: missing; {REPAIR}") from None
    except (OSError, ValueError) as exc:
        raise CacheError(f"{path}: unreadable ({type(exc).__name__}: {exc}); {REPAIR}") from None


def _is_file_entry(entry: object, name: str) -> bool:
    return (
        isinstance(entry, dict)
        and entry.get("file") == name
        and type(entry.get("bytes")) is int
        and isinstance(entry.get("sha256"), str)
    )


def _entry_problem(entry: object, index: int) -> str | None:
    """Why a shard's manifest entry (or marker) is not one for shard ``index``; None if it is."""
    if not isinstance(entry, dict):
        return "not a JSON object"
    stem = shard_stem(index)
    if entry.get("index") != index:
        return f"names shard {entry.get('index')!r}, not {index}"
    count = entry.get("count")
    if type(count) is not int or count < 0:
        return "lacks its count"
    if not _is_file_entry(entry.get("scenes"), stem + SCENES_EXT):
        return f"bad scenes entry (needs file {stem + SCENES_EXT}, bytes, sha256)"
    images = entry.get("images")
    if not _is_file_entry(images, stem + IMAGES_EXT) or not isinstance(images.get("shape"), list):
        return f"bad images entry (needs file {stem + IMAGES_EXT}, bytes, sha256, shape)"
    if images["shape"][:1] != [count]:
        return f"images shape {images['shape']} for {count} scenes"
    return None


def _marker_problem(marker: object, index: int) -> str | None:
    """Why a shard marker is not a consistent one for ``index`` (None when it is)."""
    problem = _entry_problem(marker, index)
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
        isinstance(m, str) and _MAP_NAME.fullmatch(m) for m in maps
    ):
        return "bad map list"
    return None


def _checked_bytes(path: Path, entry: dict) -> bytes:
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
    if _sha256(data) != entry["sha256"]:
        raise CacheError(f"{path}: sha256 differs from the recorded one (damaged); {REPAIR}")
    return data


def _check_file(path: Path, entry: dict) -> None:
    """Size and sha256 of a file, streamed (an images file is memory-mapped, not read, after)."""
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise CacheError(f"{path}: file missing; {REPAIR}") from None
    if size != entry["bytes"]:
        raise CacheError(
            f"{path}: truncated or corrupt ({size} bytes, recorded {entry['bytes']}); {REPAIR}"
        )
    if _sha256_file(path) != entry["sha256"]:
        raise CacheError(f"{path}: sha256 differs from the recorded one (damaged); {REPAIR}")


def _map_images(path: Path, entry: dict) -> np.ndarray:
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


def _parse_records(path: Path, data: bytes, kind: str) -> RecordsFile:
    try:
        parsed = RecordsFile(data)
    except RecordError as exc:
        raise CacheError(f"{path}: {exc}; {REPAIR}") from None
    if parsed.header.get("kind") != kind:
        raise CacheError(f"{path}: holds {parsed.header.get('kind')!r}, not {kind}; {REPAIR}")
    return parsed


def _scene_records(path: Path, data: bytes, tokens: list[str]) -> list[dict]:
    """The records of a verified scenes file, checked against the marker's tokens."""
    parsed = _parse_records(path, data, "scenes")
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


def _shard_problems(root: Path, index: int, marker: object) -> list[str]:
    """Everything that fails in shard ``index`` (its marker, both files, their contents)."""
    where = root / "shards" / f"{shard_stem(index)}.json"
    problem = _marker_problem(marker, index)
    if problem is not None:
        return [f"{where}: {problem}"]
    assert isinstance(marker, dict)
    stem = shard_stem(index)
    problems = []
    try:
        path = root / "shards" / (stem + SCENES_EXT)
        records = _scene_records(path, _checked_bytes(path, marker["scenes"]), marker["tokens"])
        maps = sorted({r["map_name"] for r in records})
        if maps != sorted(marker.get("maps", maps)):
            problems.append(f"{where}: lists maps {marker['maps']}, its scenes use {maps}")
    except CacheError as exc:
        problems.append(str(exc))
    try:
        path = root / "shards" / (stem + IMAGES_EXT)
        _check_file(path, marker["images"])
        _map_images(path, marker["images"])
    except CacheError as exc:
        problems.append(str(exc))
    return problems


def _map_marker_path(root: Path, name: str) -> Path:
    return root / "maps" / f"{name}.json"


class CacheWriter:
    """Writes maps and shards of one cache directory; each write is atomic."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        (self.root / "shards").mkdir(parents=True, exist_ok=True)
        (self.root / "maps").mkdir(parents=True, exist_ok=True)
        self._done: dict[int, dict] = {}  # markers of shards this writer verified or wrote
        self._maps_done: dict[str, dict] = {}

    def _marker(self, index: int) -> dict | None:
        """The marker of shard ``index`` when the shard verifies in full, else None."""
        if index not in self._done:
            path = self.root / "shards" / f"{shard_stem(index)}.json"
            try:
                marker = json.loads(path.read_text())
            except (OSError, ValueError):
                return None
            if _shard_problems(self.root, index, marker):
                return None
            self._done[index] = marker
        return self._done[index]

    def shard_done(self, index: int) -> bool:
        """True when the shard's marker exists and is consistent, its files match their recorded
        sizes and sha256, and the scenes file holds the scenes the marker lists."""
        return self._marker(index) is not None

    def shard_count(self, index: int) -> int:
        """Scenes in a finished shard (0 when it is not finished)."""
        marker = self._marker(index)
        return 0 if marker is None else int(marker["count"])

    def shard_maps(self, index: int) -> list[str]:
        """The maps the scenes of a finished shard use ([] when it is not finished)."""
        marker = self._marker(index)
        return [] if marker is None else list(marker.get("maps", []))

    def problems(self, num_shards: int) -> list[dict]:
        """Per-scene problems the finished shards recorded (sources that skip bad scenes)."""
        out = []
        for i in range(num_shards):
            marker = self._marker(i)
            if marker is not None:
                out += marker.get("stats", {}).get("problems", [])
        return out

    def map_done(self, name: str) -> bool:
        """True when the map's marker exists and its file has the recorded size and sha256."""
        if name not in self._maps_done:
            check_map_name(name, self.root / "maps")
            try:
                entry = json.loads(_map_marker_path(self.root, name).read_text())
                if not _is_file_entry(entry, f"maps/{name}.npz"):
                    return False
                _check_file(self.root / entry["file"], entry)  # size + streamed sha256
            except (OSError, ValueError, CacheError):
                return False
            self._maps_done[name] = entry
        return True

    def write_map(self, layers: MapLayers) -> None:
        name = check_map_name(layers.name, self.root / "maps")
        data = pack(layers.to_plain(), {"kind": "map", "name": name})
        _map_marker_path(self.root, name).unlink(missing_ok=True)  # the old marker goes first
        atomic_write_bytes(self.root / "maps" / f"{name}.npz", data)
        entry = {"file": f"maps/{name}.npz", "bytes": len(data), "sha256": _sha256(data)}
        atomic_write_json(_map_marker_path(self.root, name), entry)
        self._maps_done[name] = entry

    def write_shard(
        self, index: int, scenes: list[Scene], images: np.ndarray, stats: dict | None = None
    ) -> dict[str, Any]:
        """Write one shard (scenes and their (n, 4, H, W, 3) uint8 frames); return its marker."""
        if len(scenes) != len(images):
            raise ValueError(f"shard {index}: {len(scenes)} scenes but {len(images)} image stacks")
        stem = shard_stem(index)
        tokens = [s.token for s in scenes]
        scene_bytes = pack([s.to_record() for s in scenes], {"kind": "scenes", "tokens": tokens})
        images = np.ascontiguousarray(images.astype(np.uint8, copy=False))
        files = [self.root / "shards" / f"{stem}{ext}" for ext in (SCENES_EXT, IMAGES_EXT)]
        marker_path = self.root / "shards" / f"{stem}.json"
        marker_path.unlink(missing_ok=True)  # a shard being rewritten is not done meanwhile
        self._done.pop(index, None)
        digest = hashlib.sha256()

        def write_images(handle: Any) -> None:  # np.save streams into the hash as it writes
            class Tee:
                def write(self, chunk: bytes) -> int:
                    digest.update(chunk)
                    return handle.write(chunk)

            np.lib.format.write_array(Tee(), images, allow_pickle=False)

        try:
            atomic_write_bytes(files[0], scene_bytes)
            atomic_write_with(files[1], write_images)
        except BaseException:  # e.g. disk full on the images: no half shard (and its space) left
            for path in files:
                path.unlink(missing_ok=True)
            raise
        meta = {
            "index": index,
            "count": len(scenes),
            "tokens": tokens,
            "maps": sorted({s.map_name for s in scenes}),
            "scenes": {
                "file": files[0].name,
                "bytes": len(scene_bytes),
                "sha256": _sha256(scene_bytes),
            },
            "images": {
                "file": files[1].name,
                "bytes": files[1].stat().st_size,
                "sha256": digest.hexdigest(),
                "shape": list(images.shape),
            },
            "stats": stats or {},
        }
        atomic_write_json(marker_path, meta)  # the commit marker
        self._done[index] = json.loads(json.dumps(meta))
        return meta

    def finalize(
        self, header: dict[str, Any], num_shards: int, extra_problems: list[dict] | None = None
    ) -> dict[str, Any]:
        """Write ``manifest.json`` over all shards and maps; returns it. Problems the shards
        recorded (plus ``extra_problems``) go to ``problems.json``, counted by kind in the
        manifest."""
        shards = []
        for i in range(num_shards):
            marker = self._marker(i)
            if marker is None:
                raise CacheError(
                    f"{self.root}: shard {i} is missing or fails verification; {REPAIR}"
                )
            shards.append(marker)
        maps = {}
        for path in sorted((self.root / "maps").glob("*.json")):
            if not self.map_done(path.stem):
                raise CacheError(
                    f"{self.root / 'maps' / path.stem}.npz: map fails verification; {REPAIR}"
                )
            maps[path.stem] = dict(self._maps_done[path.stem])
        used = {m for s in shards for m in s.get("maps", [])}
        if used - set(maps):
            raise CacheError(
                f"{self.root}: no map file for {', '.join(sorted(used - set(maps)))}; {REPAIR}"
            )
        candidates = sum(s.get("stats", {}).get("candidates", 0) for s in shards)
        kept = sum(s.get("stats", {}).get("kept", 0) for s in shards)
        problems = [p for s in shards for p in s.get("stats", {}).get("problems", [])]
        problems += extra_problems or []
        kinds: dict[str, int] = {}
        for p in problems:
            kinds[p["kind"]] = kinds.get(p["kind"], 0) + 1
        if problems:
            atomic_write_json(self.root / "problems.json", problems)
        entries = [{k: s[k] for k in ("index", "count", "scenes", "images")} for s in shards]
        manifest = {
            **header,
            "selection": {
                "candidates": candidates,
                "kept": kept,
                "kept_fraction": kept / candidates if candidates else None,
            },
            **({"problems": dict(sorted(kinds.items()))} if problems else {}),
            "schema_version": SCHEMA_VERSION,
            "count": sum(s["count"] for s in shards),
            "maps": maps,
            "shards": entries,
            "content_hash": _content_hash(maps, entries),
        }
        atomic_write_json(self.root / "manifest.json", manifest)
        return manifest


# what SceneCache reads from a manifest, and the JSON type of each (item 8 of issue 13)
_MANIFEST_KEYS = {
    "split": str,
    "source": str,
    "seed": int,
    "count": int,
    "content_hash": str,
    "maps": dict,
    "shards": list,
}


def _manifest_problem(manifest: dict) -> str | None:
    for key, kind in _MANIFEST_KEYS.items():
        if key not in manifest:
            return f"lacks {key!r}"
        if not isinstance(manifest[key], kind) or isinstance(manifest[key], bool):
            return f"{key!r} is a {type(manifest[key]).__name__}, not a {kind.__name__}"
    for i, entry in enumerate(manifest["shards"]):
        problem = _entry_problem(entry, i)
        if problem is not None:
            return f"shard entry {i}: {problem}"
    for name, entry in manifest["maps"].items():
        if not _MAP_NAME.fullmatch(name) or not _is_file_entry(entry, f"maps/{name}.npz"):
            return f"bad map entry {name!r}"
    return None


class SceneCache:
    """Read access to a finished scene cache. Shards load lazily; images are memory-mapped.

    Opening checks the manifest's shape and that it agrees with the shard markers (counts,
    tokens, hashes, content hash); each file is checked against its sha256 when first read.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        manifest_path = self.root / "manifest.json"
        if not manifest_path.exists():
            hint = (
                " (the build was interrupted: rerun it to resume)"
                if (self.root / "build.json").exists()
                else ""
            )
            raise CacheError(f"{self.root}: not a scene cache, no manifest.json{hint}")
        try:
            self.manifest = json.loads(manifest_path.read_text())
        except (OSError, ValueError) as exc:
            raise CacheError(f"{manifest_path}: corrupt manifest ({exc}); {REPAIR}") from None
        if not isinstance(self.manifest, dict):
            raise CacheError(
                f"{manifest_path}: a manifest is a JSON object, not a "
                f"{type(self.manifest).__name__}; {REPAIR}"
            )
        if self.manifest.get("schema_version") != SCHEMA_VERSION:
            raise CacheError(
                f"{manifest_path}: schema version {self.manifest.get('schema_version')}, "
                f"this code reads {SCHEMA_VERSION}; rebuild the cache"
            )
        problem = _manifest_problem(self.manifest)
        if problem is not None:
            raise CacheError(f"{manifest_path}: {problem}; {REPAIR}")
        self._location: dict[str, tuple[int, int]] = {}
        self._order: list[str] = []
        self._tokens: dict[int, list[str]] = {}
        for shard in self.manifest["shards"]:
            index = shard["index"]
            marker_path = self.root / "shards" / f"{shard_stem(index)}.json"
            marker = _read_json(marker_path)
            problem = _marker_problem(marker, index)
            if problem is None and any(
                marker[k] != shard[k] for k in ("count", "scenes", "images")
            ):
                problem = "disagrees with the manifest's entry of this shard"
            if problem is not None:
                raise CacheError(f"{marker_path}: {problem}; {REPAIR}")
            self._tokens[index] = marker["tokens"]
            for j, token in enumerate(marker["tokens"]):
                if token in self._location:
                    raise CacheError(
                        f"{marker_path}: token {token} is also in shard "
                        f"{self._location[token][0]} (duplicate); {REPAIR}"
                    )
                self._location[token] = (index, j)
                self._order.append(token)
        if len(self._order) != self.manifest["count"]:
            raise CacheError(
                f"{manifest_path}: count {self.manifest['count']}, its shards hold "
                f"{len(self._order)} scenes; {REPAIR}"
            )
        if _content_hash(self.manifest["maps"], self.manifest["shards"]) != self.content_hash:
            raise CacheError(
                f"{manifest_path}: content hash does not match its files' hashes; {REPAIR}"
            )
        self._shard_cache: dict[int, list[dict]] = {}
        self._image_cache: dict[int, np.ndarray] = {}
        self._maps: dict[str, MapLayers] = {}

    # ---- header -----------------------------------------------------------------------------
    @property
    def split(self) -> str:
        return self.manifest["split"]

    @property
    def content_hash(self) -> str:
        return self.manifest["content_hash"]

    @property
    def tokens(self) -> list[str]:
        return list(self._order)

    def __len__(self) -> int:
        return len(self._order)

    def __contains__(self, token: str) -> bool:
        return token in self._location

    # ---- shards -----------------------------------------------------------------------------
    def _shard_entry(self, index: int) -> dict:
        return self.manifest["shards"][index]  # entry i has index i (checked when opened)

    def _records(self, index: int) -> list[dict]:
        if index not in self._shard_cache:
            path = self.root / "shards" / (shard_stem(index) + SCENES_EXT)
            data = _checked_bytes(path, self._shard_entry(index)["scenes"])
            self._shard_cache[index] = _scene_records(path, data, self._tokens[index])
        return self._shard_cache[index]

    def _images(self, index: int) -> np.ndarray:
        if index not in self._image_cache:
            entry = self._shard_entry(index)["images"]
            path = self.root / "shards" / (shard_stem(index) + IMAGES_EXT)
            _check_file(path, entry)  # once per shard: about 1 GB/s of sha256
            self._image_cache[index] = _map_images(path, entry)
        return self._image_cache[index]

    def _where(self, token: str) -> tuple[int, int]:
        try:
            return self._location[token]
        except KeyError:
            raise CacheError(f"{self.root}: no scene with token {token!r}") from None

    def scene(self, token: str) -> Scene:
        shard, j = self._where(token)
        return Scene.from_record(self._records(shard)[j])

    def images(self, token: str) -> np.ndarray:
        """(4, H, W, 3) uint8 camera frames of the history (memory-mapped, read-only)."""
        shard, j = self._where(token)
        return self._images(shard)[j]

    def __iter__(self) -> Iterator[Scene]:
        for token in self._order:
            yield self.scene(token)

    # ---- maps -------------------------------------------------------------------------------
    def map(self, name: str) -> MapLayers:
        if name not in self._maps:
            entry = self.manifest["maps"].get(name)
            if entry is None:
                raise CacheError(
                    f"{self.root}: no map {name!r} in the manifest (maps: "
                    f"{', '.join(sorted(self.manifest['maps'])) or 'none'}); {REPAIR}"
                )
            self._maps[name] = _load_map(str(self.root / entry["file"]), entry["sha256"], name)
        return self._maps[name]

    def map_patch(self, scene: Scene) -> MapLayers:
        """Map objects within NAVSIM's 100 m square around the ego centre (navsim.md §2)."""
        from drift.data.scene import EGO_FRONT_LENGTH, EGO_REAR_LENGTH

        x, y, h = scene.ego_pose
        offset = (EGO_FRONT_LENGTH - EGO_REAR_LENGTH) / 2  # rear axle → footprint centre
        centre = np.array([x + offset * np.cos(h), y + offset * np.sin(h)])
        return self.map(scene.map_name).patch(centre)

    # ---- integrity --------------------------------------------------------------------------
    def verify(self) -> list[str]:
        """Full check, one line per problem: every file against its sha256, every shard's
        contents against its marker (count, tokens in order), markers against the manifest,
        maps parsed, every scene's map present (the cheap manifest checks ran when opened)."""
        problems = []
        used: set[str] = set()
        for shard in self.manifest["shards"]:
            index = shard["index"]
            marker_path = self.root / "shards" / f"{shard_stem(index)}.json"
            try:
                marker = _read_json(marker_path)
            except CacheError as exc:
                problems.append(str(exc))
                continue
            found = _shard_problems(self.root, index, marker)
            if not found and any(marker[k] != shard[k] for k in ("count", "scenes", "images")):
                found = [f"{marker_path}: disagrees with the manifest's entry of this shard"]
            problems += found
            if not found:
                used |= set(marker.get("maps", []))
        for name, entry in self.manifest["maps"].items():
            path = self.root / entry["file"]
            try:
                _load_map.__wrapped__(str(path), entry["sha256"], name)
            except CacheError as exc:
                problems.append(str(exc))
        for name in sorted(used - set(self.manifest["maps"])):
            problems.append(f"{self.root / 'manifest.json'}: scenes use map {name}, not listed")
        return problems


@lru_cache(maxsize=16)
def _load_map(path: str, sha256: str, name: str) -> MapLayers:
    """The map at ``path`` once it matches ``sha256`` (the key: a rebuilt map is never stale)."""
    data = Path(path).read_bytes() if Path(path).is_file() else None
    if data is None:
        raise CacheError(f"{path}: map file missing; {REPAIR}")
    if _sha256(data) != sha256:
        raise CacheError(
            f"{path}: sha256 of map {name} differs from the manifest (damaged); {REPAIR}"
        )
    parsed = _parse_records(Path(path), data, "map")
    try:
        layers = MapLayers.from_plain(parsed.records())
    except (RecordError, ValueError) as exc:
        raise CacheError(f"{path}: {exc}; {REPAIR}") from None
    if layers.name != name:
        raise CacheError(f"{path}: holds map {layers.name!r}, not {name!r}; {REPAIR}")
    return layers
