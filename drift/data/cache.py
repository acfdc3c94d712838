"""Scene cache on disk: ``manifest.json`` + shards + one map per network.

Layout of a cache directory::

    build.json                      the build request (source, split, seed, count, config)
    maps/<map_name>.npz             MapLayers of each network (NAVSIM keeps one GPKG per location)
    maps/<map_name>.json            its marker: file, bytes, sha256
    shards/shard_00000.scenes.npz   the shard's Scene records (drift.data.records)
    shards/shard_00000.images.npy   (n, 4, H, W, 3) uint8 camera frames, memory-mapped on read
    shards/shard_00000.json         commit marker: count, tokens, maps, bytes and sha256 of both
    manifest.json                   written last: source, split, seed, count, schema, content hash

The writer is ``drift.data.cache_writer``; the checks every file passes before it is parsed are
``drift.data.cache_files``. Every file is written atomically (temp + rename); a shard counts only
once its marker exists and its files verify, so an interrupted or damaged build resumes at the
shards that fail.

Memory: a reader keeps at most ``max_shards_in_memory`` shards' parsed scene records and
``max_open_image_files`` memory-mapped image files (least recently used go first), so walking
a cache of any size holds a bounded amount; ``iter_shards`` / ``stream`` walk it shard by shard
and ``release`` drops a shard (or all) at once.

Trust (ARCHITECTURE.md "Trust boundaries"): caches are shared and copied between people, so
reading one runs nothing from it. Scenes and maps are NumPy arrays + JSON read with
``allow_pickle=False`` (drift.data.records); each file is checked against the sha256 its
manifest records before a byte of it is parsed (git's rule: verify what you read), so a one-bit
flip is one line naming the file; file names come from the shard index and the checked map
name, never from a marker, so a manifest cannot point a reader (or a repair) elsewhere.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from drift.data.cache_files import (
    IMAGES_EXT,
    MAP_NAME,
    REPAIR,
    SCENES_EXT,
    SCHEMA_VERSION,
    check_file,
    checked_bytes,
    content_hash,
    entry_problem,
    is_file_entry,
    load_map,
    map_images,
    marker_problem,
    read_json,
    read_map,
    scene_records,
    shard_problems,
    shard_stem,
)
from drift.data.map import MapLayers
from drift.data.scene import Scene
from drift.errors import CacheError

# default bounds of a reader's memory: parsed records of 8 shards (a synth shard is at most
# data.synth.shard_size = 100 scenes, drift/config.py) and 64 memory-mapped image files (each
# holds a file descriptor; 64 stays far below the usual 1024 per process, ulimit -n)
MAX_SHARDS_IN_MEMORY = 8
MAX_OPEN_IMAGE_FILES = 64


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
        problem = entry_problem(entry, i)
        if problem is not None:
            return f"shard entry {i}: {problem}"
    for name, entry in manifest["maps"].items():
        if not MAP_NAME.fullmatch(name) or not is_file_entry(entry, f"maps/{name}.npz"):
            return f"bad map entry {name!r}"
    return None


class SceneCache:
    """Read access to a finished scene cache. Shards load lazily; images are memory-mapped.

    Opening checks the manifest's shape and that it agrees with the shard markers (counts,
    tokens, hashes, content hash); each file is checked against its sha256 when first read.
    """

    def __init__(
        self,
        root: str | Path,
        max_shards_in_memory: int = MAX_SHARDS_IN_MEMORY,
        max_open_image_files: int = MAX_OPEN_IMAGE_FILES,
    ) -> None:
        if max_shards_in_memory < 1 or max_open_image_files < 1:
            raise ValueError("a SceneCache keeps at least one shard and one image file")
        self.root = Path(root)
        self.max_shards_in_memory = max_shards_in_memory
        self.max_open_image_files = max_open_image_files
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
            marker = read_json(marker_path)
            problem = marker_problem(marker, index)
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
        if content_hash(self.manifest["maps"], self.manifest["shards"]) != self.content_hash:
            raise CacheError(
                f"{manifest_path}: content hash does not match its files' hashes; {REPAIR}"
            )
        # least recently used first; bounded by the two limits above
        self._shard_cache: OrderedDict[int, list[dict]] = OrderedDict()
        self._image_cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._images_verified: set[int] = set()  # sha256 checked once per reader, not per open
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
    @property
    def shard_indices(self) -> list[int]:
        """The shards in order (scene order is shard by shard, each in its own order)."""
        return [shard["index"] for shard in self.manifest["shards"]]

    def shard_tokens(self, index: int) -> list[str]:
        """The tokens of shard ``index``, in its order (from its marker: nothing is loaded)."""
        return list(self._tokens[self._checked_index(index)])

    def shard_scenes(self, index: int) -> list[Scene]:
        """The scenes of shard ``index`` (its records are kept, within the bound, until released)."""
        return [Scene.from_record(record) for record in self._records(index)]

    def iter_shards(self) -> Iterator[tuple[int, list[Scene]]]:
        """(index, scenes) of every shard in order, each released once the next one is asked for,
        so a walk over the whole cache holds one shard's records at a time."""
        for index in self.shard_indices:
            held = index in self._shard_cache
            scenes = self.shard_scenes(index)
            yield index, scenes
            if not held:  # a shard someone else had loaded stays
                self.release(index)

    def stream(self, tokens: Iterable[str] | None = None) -> Iterator[Scene]:
        """The scenes of ``tokens`` (default: all, in cache order), holding at most
        ``max_shards_in_memory`` shards' records at any time; tokens grouped by shard (as the
        cache's own order is) read each shard once."""
        for token in self._order if tokens is None else tokens:
            yield self.scene(token)

    def release(self, index: int | None = None) -> None:
        """Drop shard ``index``'s parsed records and image map (all shards when None); a later
        read loads it again (its scenes file checked again, its images file not: once per reader)."""
        if index is None:
            self._shard_cache.clear()
            self._image_cache.clear()
            return
        self._shard_cache.pop(index, None)
        self._image_cache.pop(index, None)

    @property
    def shards_in_memory(self) -> list[int]:
        """Indices of the shards whose records are held now, least recently used first."""
        return list(self._shard_cache)

    @property
    def open_image_files(self) -> list[int]:
        """Indices of the shards whose image file is mapped now, least recently used first."""
        return list(self._image_cache)

    def _checked_index(self, index: int) -> int:
        if index not in self._tokens:
            raise CacheError(f"{self.root}: no shard {index!r} (shards 0..{len(self._tokens) - 1})")
        return index

    def _shard_entry(self, index: int) -> dict:
        return self.manifest["shards"][index]  # entry i has index i (checked when opened)

    def _records(self, index: int) -> list[dict]:
        if index in self._shard_cache:
            self._shard_cache.move_to_end(index)
            return self._shard_cache[index]
        path = self.root / "shards" / (shard_stem(self._checked_index(index)) + SCENES_EXT)
        data = checked_bytes(path, self._shard_entry(index)["scenes"])
        records = scene_records(path, data, self._tokens[index])
        self._shard_cache[index] = records
        while len(self._shard_cache) > self.max_shards_in_memory:
            self._shard_cache.popitem(last=False)
        return records

    def _images(self, index: int) -> np.ndarray:
        if index in self._image_cache:
            self._image_cache.move_to_end(index)
            return self._image_cache[index]
        entry = self._shard_entry(index)["images"]
        path = self.root / "shards" / (shard_stem(index) + IMAGES_EXT)
        if index not in self._images_verified:
            check_file(path, entry)  # once per shard: about 1 GB/s of sha256
            self._images_verified.add(index)
        images = map_images(path, entry)
        self._image_cache[index] = images
        while len(self._image_cache) > self.max_open_image_files:
            self._image_cache.popitem(last=False)  # views handed out keep their own mapping
        return images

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
        return self.stream()

    # ---- maps -------------------------------------------------------------------------------
    def map(self, name: str) -> MapLayers:
        if name not in self._maps:
            entry = self.manifest["maps"].get(name)
            if entry is None:
                raise CacheError(
                    f"{self.root}: no map {name!r} in the manifest (maps: "
                    f"{', '.join(sorted(self.manifest['maps'])) or 'none'}); {REPAIR}"
                )
            self._maps[name] = load_map(str(self.root / entry["file"]), entry["sha256"], name)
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
                marker = read_json(marker_path)
            except CacheError as exc:
                problems.append(str(exc))
                continue
            found = shard_problems(self.root, index, marker)
            if not found and any(marker[k] != shard[k] for k in ("count", "scenes", "images")):
                found = [f"{marker_path}: disagrees with the manifest's entry of this shard"]
            problems += found
            if not found:
                used |= set(marker.get("maps", []))
        for name, entry in self.manifest["maps"].items():
            path = self.root / entry["file"]
            try:
                read_map(str(path), entry["sha256"], name)
            except CacheError as exc:
                problems.append(str(exc))
        for name in sorted(used - set(self.manifest["maps"])):
            problems.append(f"{self.root / 'manifest.json'}: scenes use map {name}, not listed")
        return problems
