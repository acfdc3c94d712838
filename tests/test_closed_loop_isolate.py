"""A simulator crash ends its episode, not the run (drift/closed_loop/isolate.py)."""

from __future__ import annotations

import os
import signal

import pytest

from drift.closed_loop.isolate import isolated_map
from drift.errors import DriftError


def crash_on_odd(i: int) -> int:
    """A stand-in for an episode: odd calls die as SUMO does (SIGSEGV), even ones return."""
    if i % 2:
        os.kill(os.getpid(), signal.SIGSEGV)
    return 10 * i


def raise_on_two(i: int) -> int:
    if i == 2:
        raise ValueError("bad scene")
    return i


def test_a_crashed_runner_is_replaced_and_the_rest_run() -> None:
    results = sorted(isolated_map(crash_on_odd, [(i,) for i in range(5)], workers=2))
    assert [(i, kind) for i, kind, _ in results] == [
        (0, "ok"), (1, "crash"), (2, "ok"), (3, "crash"), (4, "ok"),
    ]  # fmt: skip
    assert [v for _, kind, v in results if kind == "ok"] == [0, 20, 40]
    assert all(v == -signal.SIGSEGV for _, kind, v in results if kind == "crash")


def test_a_python_error_stops_the_run_with_its_message() -> None:
    with pytest.raises(DriftError, match="ValueError: bad scene"):
        list(isolated_map(raise_on_two, [(i,) for i in range(4)], workers=1))
