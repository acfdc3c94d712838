"""Writing a scene cache: maps, shards and, last, ``manifest.json`` (layout in
``drift.data.cache``). Every file is written atomically (temp + rename); a shard counts only once
its marker exists and its files verify, so an interrupted or damaged build resumes at the shards
that fail.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from drift.data.atomic import atomic_write_bytes, atomic_write_json, atomic_write_with
from drift.data.cache_files import (
    IMAGES_EXT,
    REPAIR,
    SCENES_EXT,
    SCHEMA_VERSION,
    check_file,
    check_map_name,
    content_hash,
    is_file_entry,
    sha256_bytes,
    shard_problems,
    shard_stem,
)
from drift.data.map import MapLayers
from drift.data.records import pack
from drift.data.scene import Scene
from drift.errors import CacheError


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
            if shard_problems(self.root, index, marker):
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
                if not is_file_entry(entry, f"maps/{name}.npz"):
                    return False
                check_file(self.root / entry["file"], entry)  # size + streamed sha256
            except (OSError, ValueError, CacheError):
                return False
            self._maps_done[name] = entry
        return True

    def write_map(self, layers: MapLayers) -> None:
        name = check_map_name(layers.name, self.root / "maps")
        data = pack(layers.to_plain(), {"kind": "map", "name": name})
        _map_marker_path(self.root, name).unlink(missing_ok=True)  # the old marker goes first
        atomic_write_bytes(self.root / "maps" / f"{name}.npz", data)
        entry = {"file": f"maps/{name}.npz", "bytes": len(data), "sha256": sha256_bytes(data)}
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
                "sha256": sha256_bytes(scene_bytes),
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
            "content_hash": content_hash(maps, entries),
        }
        atomic_write_json(self.root / "manifest.json", manifest)
        return manifest
