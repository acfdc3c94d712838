"""Atomic file writes: temp file in the same directory, fsync, rename (ARCHITECTURE.md contracts)."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

from drift.errors import DriftError

TEMP_MARK = ".tmp-"  # .NAME.tmp-PID: the temp file of a write in progress (or of a killed one)
_TEMP = re.compile(r"^\..+\.tmp-(\d+)$")
NO_SPACE = (errno.ENOSPC, errno.EDQUOT)  # a full disk, or a full quota on a shared one


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temp file beside ``path``; on success fsync and rename it over ``path``.

    On any error (disk full included) the temp file is removed and ``path`` is untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}{TEMP_MARK}{os.getpid()}")
    try:
        with open(tmp, mode) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        if exc.errno in NO_SPACE:
            raise DriftError(
                f"{path}: disk full while writing (no space left or quota exceeded); free space "
                "and rerun (completed files are kept)"
            ) from None
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_open(path, "wb") as handle:
        handle.write(data)


def atomic_write_json(path: str | Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def atomic_write_with(path: str | Path, writer: Callable[[IO[Any]], None]) -> None:
    with atomic_open(path, "wb") as handle:
        writer(handle)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def remove_stale_temps(directory: str | Path) -> int:
    """Remove the temp files that killed writers (kill -9, power loss) left in ``directory``:
    ``.NAME.tmp-PID`` whose process no longer runs. A live writer's temp file is kept. Returns
    how many were removed. Resumable jobs call it on the directories they write into."""
    removed = 0
    directory = Path(directory)
    if not directory.is_dir():
        return 0
    for path in directory.iterdir():
        match = _TEMP.match(path.name)
        if match and int(match.group(1)) != os.getpid() and not _alive(int(match.group(1))):
            with contextlib.suppress(OSError):
                path.unlink()
                removed += 1
    return removed
