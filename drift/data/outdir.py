"""Output paths of the console scripts: checked before any work, one run at a time.

Two rules every command that writes follows (issue 13 items 8 and 11):

1. :func:`check_output` runs before any work: the path is of the expected kind (a directory
   for ``drift-eval --out``, a file for ``drift-predict --out``) and the directory it will be
   written in is writable. A read-only or wrong-kind path is one line, exit 2, nothing written,
   instead of a traceback after minutes of scoring.
2. :class:`OutputLock` holds an exclusive lock on the output for the whole run, so a second run
   into the same place refuses in one line that names the holder (or waits, ``--wait``) instead
   of both exiting 0 with their files mixed, or every checkpoint and metrics row twice.

The lock is ``flock`` on a small file beside the output, ``.<name>.lock`` in its parent
directory (inside the output directory itself only when the parent is not writable). flock, as
the grid's cell locks (drift/experiments/grid/ablate.py, package ``filelock``), is dropped by the
kernel when its holder dies, so a killed run never leaves a stale lock; it works across hosts on
NFS (Linux emulates it with POSIX locks there). The holder writes who it is into the file, and
removes the file when it is done (a waiter that then finds its lock on a removed file retries).
Beside rather than inside: a lock never shows up in the directory's contents (a scene cache
build requires an empty directory), and nothing is created inside the output before the run
starts.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType
from typing import Literal

from drift.errors import DriftError

Kind = Literal["dir", "file"]
LOCK_SUFFIX = ".lock"


def _nearest_existing(path: Path) -> Path:
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def check_output(path: str | Path, kind: Kind, flag: str = "--out") -> Path:
    """``path`` if it can be written as a ``kind`` ("dir" or "file"), else a DriftError.

    Checked: an existing path is of that kind; the directory the output goes into (the
    directory itself, or a file's parent) is a directory where this user may create files, or
    is to be created inside one. Nothing is created or touched.
    """
    path = Path(path)
    if path.exists():
        if kind == "dir" and not path.is_dir():
            raise DriftError(f"{flag} {path}: is a file, not a directory; give a directory path")
        if kind == "file" and path.is_dir():
            raise DriftError(
                f"{flag} {path}: is a directory, not a file; give a file path inside it"
            )
    home = path if kind == "dir" else path.parent
    existing = _nearest_existing(home.absolute())
    if not existing.is_dir():
        raise DriftError(
            f"{flag} {path}: {existing} is a file, so it cannot hold this output; choose "
            f"another {flag}"
        )
    if not os.access(existing, os.W_OK | os.X_OK):
        raise DriftError(
            f"{flag} {path}: {existing} is not writable (read-only file system or another "
            f"user's directory); choose another {flag} or make it writable"
        )
    return path


def _lock_path(path: Path) -> Path:
    """``<parent>/.<name>.lock`` of the resolved path (every spelling of one output, symlinks
    included, meets at one lock); inside the directory when its parent is not writable."""
    resolved = path.resolve()
    parent = _nearest_existing(resolved.parent)
    if resolved.name and os.access(parent, os.W_OK | os.X_OK):
        return resolved.parent / f".{resolved.name}{LOCK_SUFFIX}"
    return resolved / f".drift{LOCK_SUFFIX}"  # an existing directory: check_output ran first


def _holder(lock: Path) -> str:
    try:
        text = lock.read_text().strip()
    except OSError:
        text = ""
    return text or "another process"


class OutputLock:
    """Exclusive use of one output (a directory or a file) for the length of a ``with`` block.

    ``wait=False``: another holder is a one-line DriftError naming it. ``wait=True``: say once
    on stderr who holds it, then block until it is free. ``command`` names this run in the lock
    file (what a refused run prints), e.g. ``drift-eval``.
    """

    def __init__(
        self, path: str | Path, command: str, wait: bool = False, flag: str = "--out"
    ) -> None:
        self.path = Path(path)
        self.command = command
        self.wait = wait
        self.flag = flag
        self.lock = _lock_path(self.path)
        self._fd: int | None = None
        self._made: list[Path] = []  # folders made for the lock file, removed again when empty

    def __enter__(self) -> OutputLock:
        try:
            self._acquire()
        except BaseException:
            self._remove_made()
            raise
        return self

    def _acquire(self) -> None:
        announced = False
        while True:
            # on each try: a holder that made these folders removes them when it is done
            missing = self.lock.parent
            while not missing.exists():
                self._made.append(missing)
                missing = missing.parent
            self.lock.parent.mkdir(parents=True, exist_ok=True)
            try:
                fd = os.open(self.lock, os.O_RDWR | os.O_CREAT, 0o644)
            except FileNotFoundError:  # a holder removed the folder between mkdir and open
                continue
            try:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError as exc:
                    if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                        raise
                    holder = _holder(self.lock)
                    if not self.wait:
                        raise DriftError(
                            f"{self.flag} {self.path}: in use by {holder}; wait for it to "
                            "finish, pass --wait to start after it, or choose another "
                            f"{self.flag}"
                        ) from None
                    if not announced:
                        print(f"waiting for {holder} to finish with {self.path}", file=sys.stderr)
                        announced = True
                    fcntl.flock(fd, fcntl.LOCK_EX)
                if not self._current(fd):
                    os.close(fd)  # the holder removed the file as we got it: take the new one
                    continue
            except BaseException:
                with contextlib.suppress(OSError):
                    os.close(fd)
                raise
            break
        self._fd = fd
        since = time.strftime("%Y-%m-%d %H:%M:%S")
        os.ftruncate(fd, 0)
        os.write(fd, f"{self.command} (pid {os.getpid()} on {socket.gethostname()}, since "
                     f"{since})\n".encode())  # fmt: skip

    def _current(self, fd: int) -> bool:
        try:
            held, named = os.fstat(fd), os.stat(self.lock)
            return (held.st_dev, held.st_ino) == (named.st_dev, named.st_ino)
        except FileNotFoundError:
            return False

    def __exit__(
        self,
        kind: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        if self._fd is None:
            return
        with contextlib.suppress(OSError):
            self.lock.unlink()  # still ours: removed before the lock is dropped
        # the folders made for it too, while still held: a waiter that wakes on the old file then
        # finds them gone and makes (and later removes) them itself; removed after the close, a
        # waiter could put its lock file in them first and they would be left behind
        self._remove_made()
        os.close(self._fd)
        self._fd = None

    def _remove_made(self) -> None:
        for folder in dict.fromkeys(self._made):  # deepest first; one written into is not empty
            with contextlib.suppress(OSError):
                folder.rmdir()


@contextlib.contextmanager
def output(
    path: str | Path, kind: Kind, command: str, wait: bool = False, flag: str = "--out"
) -> Iterator[Path]:
    """:func:`check_output` then :class:`OutputLock`: what a console script wraps its work in."""
    check_output(path, kind, flag)
    with OutputLock(path, command, wait, flag):
        yield Path(path)
