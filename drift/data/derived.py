"""Where files derived from a scene cache live (the unconditional prior, the road segments).

A scene cache is an input: it may be read-only, shared between people or on a network file
system, so nothing the framework computes from it is written into it (issue 13 item 10). Derived
files go into a cache of their own, one folder per input content hash::

    $DRIFT_DERIVED_CACHE                  if set, else
    $XDG_CACHE_HOME/drift/derived         if set, else
    ~/.cache/drift/derived                (the XDG Base Directory default)
        <content hash>/prior.npz          drift/data/prior/
        <content hash>/road.npz           drift/data/drivable.py

The content hash (the manifest's, drift/data/cache.py) names the scenes exactly, so two copies
of one cache share their derived files and a rebuilt cache with other content gets new ones.
Each file also records what it was computed from and with which parameters, and is recomputed
when those differ; writes are atomic (drift/data/atomic.py), so concurrent runs never see half
a file.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from drift.data.cache import SceneCache
from drift.errors import CacheError

ENV = "DRIFT_DERIVED_CACHE"
# a sha256 in hex (drift/data/cache.py): checked, since it becomes a path component and a
# manifest is input that someone else may have written ("../x" must not escape the cache)
_HASH = re.compile(r"[0-9a-f]{64}")


def derived_root() -> Path:
    """The derived-data cache root, read from the environment at each call (tests set it)."""
    explicit = os.environ.get(ENV)
    if explicit:
        return Path(explicit).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "drift" / "derived"


def derived_dir(scenes_dir: str | Path) -> Path:
    """The folder of one scene cache's derived files (not created here: a reader must not)."""
    content_hash = SceneCache(scenes_dir).content_hash
    if not isinstance(content_hash, str) or not _HASH.fullmatch(content_hash):
        raise CacheError(
            f"{Path(scenes_dir) / 'manifest.json'}: content_hash {content_hash!r} is not a "
            "sha256 in hex; rebuild the cache"
        )
    return derived_root() / content_hash
