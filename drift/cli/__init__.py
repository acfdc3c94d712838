"""Thin console scripts: parse, call library functions, turn DriftError into exit code 2."""

from __future__ import annotations

import argparse
import signal
import sys
import textwrap
from collections.abc import Callable

INTERRUPTED = (
    "interrupted: finished work (shards, epochs, cells) is kept; rerun the same command to resume"
)
WAIT_HELP = "if another run is writing the same output, wait for it instead of refusing"
# the texts every command shares, written once (issue 13 item 12)
NO_PROGRESS_HELP = "no progress bars (for logs and CI); results and errors are printed as usual"
SET_HELP = (
    "override one config value of {what}; repeatable, e.g. --set {example}; the keys, their "
    "defaults and their ranges are the dataclasses of drift/config.py"
)
PROFILE_HELP = (
    "config profile: smoke (CI size, minutes), cpu (the embedded benchmark on CPU) or paper "
    "(real NAVSIM data, GPU); drift/config.py"
)
DATA_DIR_HELP = "root of the profile's scene caches (default: $DRIFT_DATA, else data/)"
EXECUTOR_HELP = (
    "where the work runs: local (this host's processes, the default), slurm (SLURM jobs "
    "through submitit) or ray (tasks on a Ray cluster: executor.ray.address or RAY_ADDRESS); "
    "set resources with --set executor.slurm.partition=gpu etc. (drift/executors/config.py, "
    "docs/cluster.md)"
)


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Each option shows its default, except where the default says nothing (an unset optional
    path, a flag, an empty list or string) or the help already states what it means.

    Descriptions and epilogs: an indented line (an example command) is kept as written, so it
    can be copied whole; the other lines are prose, wrapped to the terminal like option help.
    """

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        lines: list[str] = []
        prose: list[str] = []

        def flush() -> None:
            if prose:
                # paths and flags are never split: no breaks inside words or at hyphens
                lines.extend(textwrap.wrap(
                    " ".join(prose), width, initial_indent=indent, subsequent_indent=indent,
                    break_long_words=False, break_on_hyphens=False,
                ))  # fmt: skip
                prose.clear()

        for line in text.strip("\n").splitlines():
            if not line.strip():
                flush()
                lines.append("")
            elif line[:1].isspace():
                flush()
                lines.append(indent + line)
            else:
                prose.append(line.strip())
        flush()
        return "\n".join(lines)

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (
            action.default is None
            or action.default is False
            or action.default in ([], "")
            or action.default == argparse.SUPPRESS
            or "default" in text
            or not action.option_strings
        ):
            return text
        return text + " (default: %(default)s)"


def _epilog(example: str | list[str], note: str | None) -> str:
    lines = [example] if isinstance(example, str) else list(example)
    head = "example:" if len(lines) == 1 else "examples:"
    text = head + "\n" + "\n".join(f"  {line}" for line in lines)
    return text + (f"\n\n{note}" if note else "")


def make_parser(
    prog: str, description: str, example: str | list[str], note: str | None = None
) -> argparse.ArgumentParser:
    """A console script's parser: its description, defaults shown, example(s) in the epilog."""
    return argparse.ArgumentParser(
        prog=prog,
        description=description,
        epilog=_epilog(example, note),
        formatter_class=HelpFormatter,
    )


def add_command(
    commands: argparse._SubParsersAction,
    name: str,
    summary: str,
    example: str | list[str],
    description: str | None = None,
    note: str | None = None,
) -> argparse.ArgumentParser:
    """A subcommand: ``summary`` in the parent's list, ``description`` (default: the summary)
    atop its own --help, example(s) in its epilog."""
    return commands.add_parser(
        name,
        help=summary,
        description=description or summary[0].upper() + summary[1:] + ".",
        epilog=_epilog(example, note),
        formatter_class=HelpFormatter,
    )


def add_commands(parser: argparse.ArgumentParser) -> argparse._SubParsersAction:
    """The subcommand slot of a script with several commands (``PROG COMMAND --help``)."""
    return parser.add_subparsers(
        dest="command", required=True, metavar="COMMAND",
        help=f"one of the commands below; {parser.prog} COMMAND --help for its options",
    )  # fmt: skip


def add_set(
    parser: argparse.ArgumentParser,
    what: str = "the profile",
    example: str = "train.batch_size=32",
    dest: str = "overrides",
) -> None:
    """``--set KEY=VALUE``: a repeatable config override (drift/config.py load_config)."""
    parser.add_argument(
        "--set", dest=dest, action="append", default=[], metavar="KEY=VALUE",
        help=SET_HELP.format(what=what, example=example),
    )  # fmt: skip


def add_no_progress(parser: argparse.ArgumentParser) -> None:
    """``--no-progress``: no tqdm bars (they fill log files and CI output)."""
    parser.add_argument("--no-progress", action="store_true", help=NO_PROGRESS_HELP)


def add_profile(parser: argparse.ArgumentParser, default: str = "cpu") -> None:
    """``--profile``: smoke, cpu or paper (drift/config.py PROFILES)."""
    parser.add_argument("--profile", default=default, help=PROFILE_HELP)


def add_data_dir(parser: argparse.ArgumentParser) -> None:
    """``--data-dir``: where the profile's splits are found or built (drift/data/build.py)."""
    parser.add_argument("--data-dir", default=None, help=DATA_DIR_HELP)


def add_executor(parser: argparse.ArgumentParser, with_set: bool = False) -> None:
    """``--executor local|slurm|ray`` (drift/executors). ``with_set``: the command has no
    ``--set`` of its own, so give it one that takes ``executor.*`` keys only."""
    parser.add_argument(
        "--executor", default=None, choices=("local", "slurm", "ray"), help=EXECUTOR_HELP
    )
    if with_set:
        parser.add_argument(
            "--set", dest="overrides", action="append", default=[], metavar="executor.KEY=VALUE",
            help="an executor setting, e.g. --set executor.slurm.partition=gpu; repeatable; the "
            "keys and defaults: the executor section of drift/config.py "
            "(drift/executors/config.py)",
        )  # fmt: skip


def executor_from_args(args: argparse.Namespace, profile: str | None = None, only: bool = False):  # noqa: ANN201
    """The ``executor.*`` section of ``profile`` (default ``args.profile``, else cpu) with the
    ``--set`` overrides and ``--executor`` applied. ``only``: every ``--set`` must be an
    ``executor.*`` key (commands without a config of their own)."""
    from drift.config import load_config
    from drift.errors import ConfigError

    overrides = list(getattr(args, "overrides", None) or [])
    if only:
        bad = [o for o in overrides if not o.strip().startswith("executor.")]
        if bad:
            raise ConfigError(
                f"--set {bad[0]}: this command takes executor.* settings only, e.g. "
                "--set executor.slurm.partition=gpu"
            )
    name = profile or getattr(args, "profile", None) or "cpu"
    if name == "cpu" and not overrides and not args.executor:
        # nothing asked of the cpu profile: its executor.* is the dataclass's default (local;
        # tests/test_executors_data.py), built without the whole config, whose validation
        # imports the registries and torch: drift-eval and drift-data prior refuse a first
        # mistake before any heavy import (tests/test_imports.py)
        from omegaconf import OmegaConf

        from drift.executors.config import ExecutorConfig

        return OmegaConf.structured(ExecutorConfig())
    if args.executor:
        overrides.append(f"executor.kind={args.executor}")
    return load_config(name, overrides).executor


def add_wait(parser: argparse.ArgumentParser) -> None:
    """``--wait``: queue behind the run that holds the output (drift/data/outdir.py)."""
    parser.add_argument("--wait", action="store_true", help=WAIT_HELP)


def run(main: Callable[[list[str] | None], int | None], argv: list[str] | None = None) -> int:
    """Run a CLI body; user errors print one line to stderr and exit 2, no traceback."""
    from drift.data.workers import sigterm_as_interrupt
    from drift.errors import DriftError

    try:
        # SIGTERM takes Ctrl-C's path in every command, serial ones too (one line, exit 143,
        # atomic writes: nothing half-written); pools and the trainer install their own inside
        with sigterm_as_interrupt():
            return int(main(argv) or 0)
    except DriftError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM raised as one (drift/data/workers.py)
        # an interrupt that knows where it stopped says so (``message``, e.g. the trainer's)
        print(getattr(exc, "message", None) or INTERRUPTED, file=sys.stderr)
        # 128 + signal number, as a shell reports a process killed by it: 130 Ctrl-C, 143 SIGTERM
        return 128 + int(getattr(exc, "signum", signal.SIGINT))
