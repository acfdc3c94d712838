"""``drift-data show`` writes the figure format its ``--out`` extension names, or refuses it."""

from __future__ import annotations

from pathlib import Path

import pytest

from drift.data.cache import SceneCache
from drift.data.show import show_scene
from drift.errors import DriftError

MAGIC = {".png": b"\x89PNG", ".jpg": b"\xff\xd8\xff", ".pdf": b"%PDF", ".svg": b"<?xml"}


@pytest.mark.parametrize("suffix", sorted(MAGIC))
def test_show_writes_the_format_of_its_extension(
    tiny_cache: SceneCache, tmp_path: Path, suffix: str
) -> None:
    out = tmp_path / f"scene{suffix}"
    show_scene(tiny_cache.root, None, out)
    assert out.read_bytes().startswith(MAGIC[suffix])


def test_show_refuses_an_unknown_extension_before_any_work(tmp_path: Path) -> None:
    out = tmp_path / "scene.gif"
    # the cache path does not exist: the extension is checked first, so the error names it
    with pytest.raises(DriftError, match=r"unknown figure extension '\.gif'"):
        show_scene(tmp_path / "no-cache", None, out)
    assert not out.exists()
