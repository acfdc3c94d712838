"""Thin console scripts: parse, call library functions, turn DriftError into exit code 2."""

from __future__ import annotations

import argparse
import signal
import sys
from collections.abc import Callable

INTERRUPTED = (
    "interrupted: finished work (shards, epochs, cells) is kept; rerun the same command to resume"
)
WAIT_HELP = "if another run is writing the same output, wait for it instead of refusing"


def add_wait(parser: argparse.ArgumentParser) -> None:
    """``--wait``: queue behind the run that holds the output (drift/data/outdir.py)."""
    parser.add_argument("--wait", action="store_true", help=WAIT_HELP)


def run(main: Callable[[list[str] | None], int | None], argv: list[str] | None = None) -> int:
    """Run a CLI body; user errors print one line to stderr and exit 2, no traceback."""
    from drift.errors import DriftError

    try:
        return int(main(argv) or 0)
    except DriftError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM raised as one (drift/data/workers.py)
        # an interrupt that knows where it stopped says so (``message``, e.g. the trainer's)
        print(getattr(exc, "message", None) or INTERRUPTED, file=sys.stderr)
        # 128 + signal number, as a shell reports a process killed by it: 130 Ctrl-C, 143 SIGTERM
        return 128 + int(getattr(exc, "signum", signal.SIGINT))
