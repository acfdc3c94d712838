"""Run one drift console script with a fault injected into its atomic writes (tests/test_faults.py).

    python -m tests.fault_child MODE NAME MODULE [ARGS ...]

The first atomic write (drift/data/atomic.py) of a file whose name contains NAME writes half of
its bytes into the temp file, then

- ``kill``: SIGKILLs this process (a kill -9 in the middle of a write: the worst moment), or
- ``enospc``: fails with OSError(ENOSPC), as a full disk does (writes past the free space).

MODULE (e.g. ``drift.cli.data``) then runs as ``python -m MODULE ARGS``: the real CLI path.
"""

from __future__ import annotations

import builtins
import errno
import os
import runpy
import signal
import sys
from typing import Any

import drift.data.atomic as atomic


class _Faulty:
    def __init__(self, handle: Any, mode: str) -> None:
        self._handle, self._mode = handle, mode

    def write(self, data: bytes) -> int:
        self._handle.write(data[: len(data) // 2])
        self._handle.flush()
        os.fsync(self._handle.fileno())
        if self._mode == "kill":
            os.kill(os.getpid(), signal.SIGKILL)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._handle, name)

    def __enter__(self) -> _Faulty:
        return self

    def __exit__(self, *exc: Any) -> Any:
        return self._handle.__exit__(*exc)


def main() -> None:
    mode, name, module, *args = sys.argv[1:]
    assert mode in ("kill", "enospc"), mode
    fired = []

    def faulty_open(file: Any, *a: Any, **k: Any) -> Any:
        handle = builtins.open(file, *a, **k)
        base = os.path.basename(str(file))
        if not fired and name in base and atomic.TEMP_MARK in base:
            fired.append(base)
            return _Faulty(handle, mode)
        return handle

    atomic.open = faulty_open  # atomic_open's module-level name lookup finds this first
    sys.argv = [module, *args]
    runpy.run_module(module, run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()
