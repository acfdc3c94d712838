"""One way to run worker processes: a spawn pool that stops with its parent, on SIGINT or SIGTERM.

Every command with ``--workers`` (drift-data build and prior, drift-eval, drift-bench scorer) runs
its pool through :func:`worker_pool`, and drift-ablate's cell processes use the same pieces
(:func:`sigterm_as_interrupt`, :func:`stop_processes`). The contract:

- SIGTERM (``kill``, a scheduler's stop, a container shutdown) takes the path of Ctrl-C: it is
  raised in the main thread as :class:`Interrupted`, a ``KeyboardInterrupt``; without this a
  SIGTERM ends the parent at once and leaves its spawn workers (and through them
  multiprocessing's resource tracker) running as orphans that keep writing.
- On any exception the pool cancels what has not started, terminates its workers, waits
  ``grace_s`` and kills what is left, so no process outlives the command. Work in progress is
  lost, never half-written: outputs are written atomically (drift/data/atomic.py).
- Workers ignore SIGINT: a terminal's Ctrl-C reaches the whole process group, and the parent
  (not each worker with its own traceback) decides how they stop.
- The previous handlers are restored on exit; nothing outside the ``with`` block changes.

``drift.cli.run`` turns the interrupt into one line and exit code 128 + signal number (130 for
Ctrl-C, 143 for SIGTERM, as a shell reports a process killed by that signal).
"""

from __future__ import annotations

import contextlib
import multiprocessing
import signal
import sys
import threading
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from drift.errors import DriftError

GRACE_S = 10.0  # seconds a terminated worker gets to exit before SIGKILL (a SUMO step, a write)


class Interrupted(KeyboardInterrupt):
    """A stop signal raised as Ctrl-C's exception, so that one path handles both."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_interrupted(signum: int, frame: Any) -> None:
    raise Interrupted(signum)


def _on_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`Interrupted` in the main thread (Python runs
    signal handlers there only: elsewhere this is a no-op and the caller's handlers stay)."""
    if not _on_main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_interrupted)
    try:
        yield
    finally:  # None: a handler not installed from Python; fall back to the default
        signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """Ignore SIGINT / SIGTERM while workers are being stopped: a second Ctrl-C must not cut
    the cleanup short and leave the rest of the workers behind (it takes at most grace_s)."""
    if not _on_main_thread():
        yield
        return
    previous = {s: signal.signal(s, signal.SIG_IGN) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, signal.SIG_DFL if handler is None else handler)


def stop_processes(processes: Iterable[Any], grace_s: float = GRACE_S) -> None:
    """Terminate (SIGTERM) every live process, wait up to ``grace_s`` for each, then SIGKILL.

    ``processes``: ``multiprocessing.Process`` objects (a pool's workers, drift-ablate's cells).
    """
    processes = [p for p in processes if p.pid is not None]  # started ones only
    with _signals_deferred():
        for process in processes:
            if process.is_alive():
                process.terminate()
        for process in processes:
            process.join(grace_s)
            if process.is_alive():
                process.kill()
                process.join()


def stop_pool(pool: ProcessPoolExecutor, grace_s: float = GRACE_S) -> None:
    """Cancel what has not started and end the pool's workers now."""
    with _signals_deferred():
        stop_processes((getattr(pool, "_processes", None) or {}).values(), grace_s)
        pool.shutdown(wait=True, cancel_futures=True)


def _init_worker(initializer: Callable[..., Any] | None, initargs: tuple) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops us (module docstring)
    if initializer is not None:
        initializer(*initargs)


def _exit_on_sigterm(signum: int, frame: Any) -> None:
    sys.exit(128 + signum)


def worker_process(target: Callable[..., Any], *args: Any) -> Any:
    """``target(*args)`` as the body of a worker ``Process`` that its parent stops: SIGINT
    ignored (module docstring), SIGTERM a clean ``SystemExit`` so the ``finally`` blocks and
    multiprocessing's finalizers run (a lock released, its semaphores unregistered: a killed
    worker's make the resource tracker warn of leaks). ``target``: module-level (by name)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    try:
        return target(*args)
    except KeyboardInterrupt as exc:  # code inside that raises SIGTERM as an interrupt (the
        # trainer's, or a pool of this worker's own): the same quiet exit, no traceback
        sys.exit(128 + int(getattr(exc, "signum", signal.SIGINT)))


@contextlib.contextmanager
def worker_pool(
    max_workers: int,
    initializer: Callable[..., Any] | None = None,
    initargs: tuple = (),
    grace_s: float = GRACE_S,
) -> Iterator[ProcessPoolExecutor]:
    """A spawn ``ProcessPoolExecutor`` that stops with its parent (module docstring).

    spawn, not fork: libsumo keeps one simulation per process and the trainer calls in with
    torch's threads running, neither of which survives a fork. ``initializer`` runs in every
    worker (a module-level function: it travels by name).
    """
    context = multiprocessing.get_context("spawn")
    with sigterm_as_interrupt():
        pool = ProcessPoolExecutor(
            max_workers=max_workers,
            mp_context=context,
            initializer=_init_worker,
            initargs=(initializer, initargs),
        )
        try:
            yield pool
            pool.shutdown(wait=True)
        except BaseException:  # a worker's error, Ctrl-C, SIGTERM: no worker outlives the block
            stop_pool(pool, grace_s)
            raise


def check_workers(workers: int, flag: str = "--workers") -> int:
    """``workers`` if it is a usable process count (≥ 1), else a one-line DriftError."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise DriftError(f"{flag} {workers}: need at least 1 process (1 = no worker processes)")
    return workers
