"""Scene cache on disk: ``manifest.json`` + shards + one map per network.

Layout of a cache directory::

    build.json                   the build request (source, split, seed, count, source config)
    maps/<map_name>.pkl          MapLayers of each network (NAVSIM keeps one GPKG per location)
    shards/shard_00000.pkl       list of Scene records (pickle protocol 5)
    shards/shard_00000.images.npy  (n, 4, H, W, 3) uint8 camera frames, memory-mapped on read
    shards/shard_00000.json      commit marker: count, tokens, byte sizes and sha256 of both files
    manifest.json                written last: source, split, seed, count, schema, content hash

Every file is written atomically (temp + rename); a shard counts only once its marker exists, so
an interrupted build leaves no half-written shard and resumes at the first missing one.
"""

from __future__ import annotations

import hashlib
import io
import json
import pickle
from collections.abc import Iterator
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from drift.data.atomic import atomic_write_bytes, atomic_write_json
from drift.data.map import MapLayers
from drift.data.scene import Scene
from drift.errors import CacheError

SCHEMA_VERSION = 1


def shard_stem(index: int) -> str:
    return f"shard_{index:05d}"


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _npy_bytes(images: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(images), allow_pickle=False)
    return buffer.getvalue()


class CacheWriter:
    """Writes maps and shards of one cache directory; each write is atomic."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        (self.root / "shards").mkdir(parents=True, exist_ok=True)
        (self.root / "maps").mkdir(parents=True, exist_ok=True)

    def shard_done(self, index: int) -> bool:
        """True when the shard's marker exists and its files have the recorded sizes."""
        marker = self.root / "shards" / f"{shard_stem(index)}.json"
        if not marker.exists():
            return False
        try:
            meta = json.loads(marker.read_text())
            for key in ("scenes", "images"):
                if (self.root / "shards" / meta[key]["file"]).stat().st_size != meta[key]["bytes"]:
                    return False
        except (OSError, ValueError, KeyError):
            return False
        return True

    def shard_count(self, index: int) -> int:
        """Scenes in a finished shard (0 when it is not finished)."""
        if not self.shard_done(index):
            return 0
        return int(
            json.loads((self.root / "shards" / f"{shard_stem(index)}.json").read_text())["count"]
        )

    def problems(self, num_shards: int) -> list[dict]:
        """Per-scene problems the finished shards recorded (sources that skip bad scenes)."""
        out = []
        for i in range(num_shards):
            marker = self.root / "shards" / f"{shard_stem(i)}.json"
            if self.shard_done(i):
                out += json.loads(marker.read_text()).get("stats", {}).get("problems", [])
        return out

    def write_map(self, layers: MapLayers) -> None:
        path = self.root / "maps" / f"{layers.name}.pkl"
        layers._index = None  # the STRtree is rebuilt on read
        atomic_write_bytes(path, pickle.dumps(layers, protocol=5))

    def write_shard(
        self, index: int, scenes: list[Scene], images: np.ndarray, stats: dict | None = None
    ) -> dict[str, Any]:
        """Write one shard (scenes and their (n, 4, H, W, 3) uint8 frames); return its marker."""
        if len(scenes) != len(images):
            raise ValueError(f"shard {index}: {len(scenes)} scenes but {len(images)} image stacks")
        stem = shard_stem(index)
        scene_bytes = pickle.dumps([s.to_record() for s in scenes], protocol=5)
        image_bytes = _npy_bytes(images.astype(np.uint8))
        files = [self.root / "shards" / f"{stem}{ext}" for ext in (".pkl", ".images.npy")]
        try:
            atomic_write_bytes(files[0], scene_bytes)
            atomic_write_bytes(files[1], image_bytes)
        except BaseException:  # e.g. disk full on the images: no half shard (and its space) left
            for path in files:
                path.unlink(missing_ok=True)
            raise
        meta = {
            "index": index,
            "count": len(scenes),
            "tokens": [s.token for s in scenes],
            "scenes": {
                "file": f"{stem}.pkl",
                "bytes": len(scene_bytes),
                "sha256": _sha256(scene_bytes),
            },
            "images": {
                "file": f"{stem}.images.npy",
                "bytes": len(image_bytes),
                "sha256": _sha256(image_bytes),
                "shape": list(images.shape),
            },
            "stats": stats or {},
        }
        atomic_write_json(self.root / "shards" / f"{stem}.json", meta)  # the commit marker
        return meta

    def finalize(
        self, header: dict[str, Any], num_shards: int, extra_problems: list[dict] | None = None
    ) -> dict[str, Any]:
        """Write ``manifest.json`` over all shards and maps; returns it. Problems the shards
        recorded (plus ``extra_problems``) go to ``problems.json``, counted by kind in the
        manifest."""
        shards = []
        for i in range(num_shards):
            if not self.shard_done(i):
                raise CacheError(f"{self.root}: shard {i} is missing; rerun the build to finish it")
            shards.append(json.loads((self.root / "shards" / f"{shard_stem(i)}.json").read_text()))
        maps = {}
        for path in sorted((self.root / "maps").glob("*.pkl")):
            maps[path.stem] = {"file": f"maps/{path.name}", "sha256": _sha256(path.read_bytes())}
        digest = hashlib.sha256()
        for name in sorted(maps):
            digest.update(maps[name]["sha256"].encode())
        for shard in shards:
            digest.update(shard["scenes"]["sha256"].encode())
            digest.update(shard["images"]["sha256"].encode())
        candidates = sum(s.get("stats", {}).get("candidates", 0) for s in shards)
        kept = sum(s.get("stats", {}).get("kept", 0) for s in shards)
        problems = [p for s in shards for p in s.get("stats", {}).get("problems", [])]
        problems += extra_problems or []
        kinds: dict[str, int] = {}
        for p in problems:
            kinds[p["kind"]] = kinds.get(p["kind"], 0) + 1
        if problems:
            atomic_write_json(self.root / "problems.json", problems)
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
            "shards": [{k: s[k] for k in ("index", "count", "scenes", "images")} for s in shards],
            "content_hash": digest.hexdigest(),
        }
        atomic_write_json(self.root / "manifest.json", manifest)
        return manifest


class SceneCache:
    """Read access to a finished scene cache. Shards load lazily; images are memory-mapped."""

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
        except ValueError as exc:
            raise CacheError(
                f"{manifest_path}: corrupt manifest ({exc}); rebuild the cache"
            ) from None
        if self.manifest.get("schema_version") != SCHEMA_VERSION:
            raise CacheError(
                f"{manifest_path}: schema version {self.manifest.get('schema_version')}, "
                f"this code reads {SCHEMA_VERSION}; rebuild the cache"
            )
        self._location: dict[str, tuple[int, int]] = {}
        self._order: list[str] = []
        for shard in self.manifest["shards"]:
            marker = self.root / "shards" / f"{shard_stem(shard['index'])}.json"
            try:
                tokens = json.loads(marker.read_text())["tokens"]
            except (OSError, ValueError, KeyError) as exc:
                raise CacheError(
                    f"{marker}: unreadable shard marker ({exc}); rebuild this shard"
                ) from None
            for j, token in enumerate(tokens):
                self._location[token] = (shard["index"], j)
                self._order.append(token)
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
        return next(s for s in self.manifest["shards"] if s["index"] == index)

    def _check_size(self, path: Path, expected: int) -> None:
        try:
            size = path.stat().st_size
        except FileNotFoundError:
            raise CacheError(
                f"{path}: shard file missing; rerun the build to recreate it"
            ) from None
        if size != expected:
            raise CacheError(
                f"{path}: truncated or corrupt shard ({size} bytes, manifest says {expected}); "
                "delete it and rerun the build"
            )

    def _records(self, index: int) -> list[dict]:
        if index not in self._shard_cache:
            entry = self._shard_entry(index)
            path = self.root / "shards" / entry["scenes"]["file"]
            self._check_size(path, entry["scenes"]["bytes"])
            try:
                with open(path, "rb") as handle:
                    self._shard_cache[index] = pickle.load(handle)
            except Exception as exc:  # any unpickling failure means a damaged file
                raise CacheError(
                    f"{path}: corrupt shard ({type(exc).__name__}: {exc}); delete it and rerun the build"
                ) from None
        return self._shard_cache[index]

    def _images(self, index: int) -> np.ndarray:
        if index not in self._image_cache:
            entry = self._shard_entry(index)
            path = self.root / "shards" / entry["images"]["file"]
            self._check_size(path, entry["images"]["bytes"])
            try:
                self._image_cache[index] = np.load(path, mmap_mode="r")
            except Exception as exc:
                raise CacheError(
                    f"{path}: corrupt image shard ({type(exc).__name__}: {exc}); delete it and rerun the build"
                ) from None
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
            self._maps[name] = _load_map(str(self.root / "maps" / f"{name}.pkl"))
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
        """Full check of every file against its sha256; returns one line per problem."""
        problems = []
        for shard in self.manifest["shards"]:
            for key in ("scenes", "images"):
                path = self.root / "shards" / shard[key]["file"]
                if not path.exists():
                    problems.append(f"{path}: missing")
                elif _sha256(path.read_bytes()) != shard[key]["sha256"]:
                    problems.append(f"{path}: content differs from the manifest (corrupt)")
        for name, entry in self.manifest["maps"].items():
            path = self.root / entry["file"]
            if not path.exists() or _sha256(path.read_bytes()) != entry["sha256"]:
                problems.append(f"{path}: missing or corrupt map {name}")
        return problems


@lru_cache(maxsize=16)
def _load_map(path: str) -> MapLayers:
    try:
        with open(path, "rb") as handle:
            layers = pickle.load(handle)
    except FileNotFoundError:
        raise CacheError(f"{path}: map file missing; rebuild the cache") from None
    except Exception as exc:
        raise CacheError(
            f"{path}: corrupt map file ({type(exc).__name__}); rebuild the cache"
        ) from None
    return layers
