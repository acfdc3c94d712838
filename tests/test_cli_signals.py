"""Every console script, serial ones too, ends on SIGTERM with one line and exit 143."""

from __future__ import annotations

import os
import signal
import time

import pytest

from drift.cli import INTERRUPTED, run


def _killed_by(signum: int):  # noqa: ANN202
    def main(argv: list[str] | None) -> int:
        os.kill(os.getpid(), signum)  # a real signal to this process, as `kill` sends it
        time.sleep(5)  # the handler raises before this ends
        raise AssertionError("the signal did not stop the command")

    return main


@pytest.mark.parametrize(("signum", "code"), [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_serial_command_stops_with_one_line(
    signum: int, code: int, capsys: pytest.CaptureFixture
) -> None:
    before = signal.getsignal(signal.SIGTERM)
    assert run(_killed_by(signum), []) == code
    assert capsys.readouterr().err.strip() == INTERRUPTED
    assert signal.getsignal(signal.SIGTERM) is before  # the handler is the caller's again
