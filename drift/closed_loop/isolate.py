"""Episodes in processes a simulator crash cannot take down with it (issue 18 item 5).

SUMO can crash inside ``simulationStep`` (a segmentation fault, seen once a planner had put the
ego somewhere SUMO's lane mapping does not expect). That kills the process, and with it any
pool or grid worker running it. Each runner here is a spawn process that runs episodes one
after another. When it dies, the episode it held is recorded as ``simulator_crash`` with the
exit code, a new runner takes the next episode, and the run goes on. A Python error in an
episode still stops the run with its message (planner faults never get here: they end their
episode, episode.py).
"""

from __future__ import annotations

import multiprocessing
import queue
import signal
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from typing import Any

from drift.errors import DriftError


def _runner_loop(conn: Any, fn: Callable[..., Any]) -> None:  # pragma: no cover - a child
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops us (drift/data/workers.py)
    while True:
        call = conn.recv()
        if call is None:
            return
        try:
            conn.send(("ok", fn(*call)))
        except Exception as exc:
            conn.send(("error", f"{type(exc).__name__}: {str(exc).strip().splitlines()[0]}"
                       if str(exc).strip() else type(exc).__name__))  # fmt: skip


class Runner:
    """One spawn process running ``fn(*call)`` for call after call; restarted after a crash."""

    def __init__(self, fn: Callable[..., Any]) -> None:
        self.fn = fn
        self.process: Any = None
        self._start()

    def _start(self) -> None:
        context = multiprocessing.get_context("spawn")
        self.conn, child = context.Pipe()
        self.process = context.Process(target=_runner_loop, args=(child, self.fn), daemon=True)
        self.process.start()
        child.close()

    def run(self, call: tuple) -> tuple[str, Any]:
        """("ok", result), ("error", message) or ("crash", exit code)."""
        try:
            self.conn.send(call)
            return self.conn.recv()
        except (EOFError, OSError):
            self.process.join(10)
            code = self.process.exitcode
            self._start()
            return "crash", code

    def close(self) -> None:
        try:
            self.conn.send(None)
        except OSError:
            pass
        self.process.join(10)
        if self.process.is_alive():
            self.process.kill()


def isolated_map(fn: Callable[..., Any], calls: Sequence[tuple], workers: int = 1
                 ) -> Iterator[tuple[int, str, Any]]:  # fmt: skip
    """``(i, kind, value)`` per call as they finish: kind "ok" (value: the result), "crash"
    (value: the runner's exit code). A Python error raises DriftError; runners end with it."""
    runners: queue.Queue = queue.Queue()
    made = [Runner(fn) for _ in range(max(1, min(workers, len(calls))))]
    for runner in made:
        runners.put(runner)

    def one(i: int) -> tuple[int, str, Any]:
        runner = runners.get()
        try:
            kind, value = runner.run(calls[i])
        finally:
            runners.put(runner)
        return i, kind, value

    try:
        with ThreadPoolExecutor(len(made)) as pool:
            futures = {pool.submit(one, i) for i in range(len(calls))}
            while futures:
                finished, futures = wait(futures, return_when=FIRST_COMPLETED)
                for future in finished:
                    i, kind, value = future.result()
                    if kind == "error":
                        for f in futures:
                            f.cancel()
                        raise DriftError(f"episode {i}: {value}")
                    yield i, kind, value
    finally:
        for runner in made:
            runner.close()
