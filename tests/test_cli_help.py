"""Every console script's --help: a description, a help text on every argument, the defaults
shown (without "(default: None)" noise), and an example per (sub)command that parses and names
real profiles, grids, files and config keys (issue 13 item 12). In-process and fast; one
subprocess checks that --help stays quick (no torch before parsing)."""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from drift.cli import ablate, bench, data, predict, report, sim, sweep, train
from drift.cli import eval as eval_cli

REPO = Path(__file__).resolve().parents[1]
# every console script of pyproject.toml [project.scripts], and drift-eval's golden command
BUILDERS: dict[str, Callable[[], argparse.ArgumentParser]] = {
    "drift-data": data.build_parser,
    "drift-train": train.build_parser,
    "drift-eval": eval_cli.build_parser,
    "drift-eval golden": eval_cli.build_golden_parser,
    "drift-predict": predict.build_parser,
    "drift-ablate": ablate.build_parser,
    "drift-report": report.build_parser,
    "drift-sweep": sweep.build_parser,
    "drift-bench": bench.build_parser,
    "drift-sim": sim.build_parser,
}
NOISE = (
    "(default: None)",
    "(default: False)",
    "(default: [])",
    "(default: )",
    "(default: ==SUPPRESS==)",
)


def walk(parser: argparse.ArgumentParser) -> Iterator[argparse.ArgumentParser]:
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from walk(sub)


def all_parsers() -> list[argparse.ArgumentParser]:
    return [p for build in BUILDERS.values() for p in walk(build())]


PARSERS = {p.prog: p for p in all_parsers()}


@pytest.fixture(autouse=True)
def wide_terminal(monkeypatch: pytest.MonkeyPatch) -> None:
    """argparse wraps at $COLUMNS; wide, so a default is never split across lines."""
    monkeypatch.setenv("COLUMNS", "400")


def test_every_console_script_and_subcommand_is_walked() -> None:
    from importlib.metadata import entry_points

    scripts = {
        e.name for e in entry_points(group="console_scripts") if e.value.startswith("drift.")
    }
    assert len(scripts) == 9
    assert scripts <= set(PARSERS)
    for name in ("build", "export-navsim", "prepare", "info", "show", "verify", "prior",
                 "curation-stats"):  # fmt: skip
        assert f"drift-data {name}" in PARSERS
    for name in ("create", "run", "best"):
        assert f"drift-sweep {name}" in PARSERS
    for name in ("scorer", "latency", "train-throughput", "closed-loop"):
        assert f"drift-bench {name}" in PARSERS


def _examples(parser: argparse.ArgumentParser) -> list[str]:
    return [
        line.strip()
        for line in (parser.epilog or "").splitlines()
        if line.strip().startswith(parser.prog + " ")
    ]


@pytest.mark.parametrize("prog", sorted(PARSERS))
def test_help_has_description_argument_help_and_defaults(prog: str) -> None:
    parser = PARSERS[prog]
    assert parser.description and parser.description.strip(), prog
    text = parser.format_help()
    flat = " ".join(text.split())
    for noise in NOISE:
        assert noise not in flat, (prog, noise)
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        name = "/".join(action.option_strings) or action.dest
        assert action.help and action.help.strip() and action.help != argparse.SUPPRESS, (
            prog,
            name,
        )
        default = action.default
        meaningful = not (
            default is None or default is False or default in ([], "", argparse.SUPPRESS)
        )
        if action.option_strings and meaningful:
            assert f"(default: {action.default})" in flat, (prog, name)
        if "--set" in action.option_strings:
            assert "--set " in action.help and "drift/config.py" in action.help, prog
        if "--no-progress" in action.option_strings:
            assert "progress bars" in action.help, prog
    # the epilog keeps its lines (RawDescriptionHelpFormatter): an example is one line
    examples = _examples(parser)
    assert examples, f"{prog}: no example in the epilog"
    for line in examples:
        assert line in text, (prog, line)


@pytest.mark.parametrize("prog", sorted(PARSERS))
def test_examples_parse_and_name_real_things(prog: str) -> None:
    """An example must work on a fresh clone: it parses, its profile and grid exist, its repo
    files exist, and its --set keys are real config keys with valid values."""
    from drift.config import PROFILES, load_config
    from drift.experiments.grid.grid import load_grid

    parser = PARSERS[prog]
    for line in _examples(parser):
        words = shlex.split(line, comments=True)
        args = parser.parse_args(words[len(prog.split()) :])
        profile = getattr(args, "profile", None) or "cpu"
        assert profile in PROFILES, (line, profile)
        if getattr(args, "overrides", None):
            load_config(profile, args.overrides)
        if getattr(args, "grid", None):
            load_grid(args.grid)
        for word in words:
            if word.startswith(("tests/", "sweeps/", "ablations/", "drift/")):
                assert (REPO / word).exists(), (line, word)


def test_prior_help_names_the_derived_data_cache() -> None:
    text = " ".join(PARSERS["drift-data prior"].format_help().split())
    assert "DIR/prior.npz" not in text
    assert "derived-data cache" in text and "DRIFT_DERIVED_CACHE" in text


def test_set_and_no_progress_share_one_text() -> None:
    """Written once (drift/cli/__init__.py): every --no-progress reads the same."""
    helps = {
        action.help
        for parser in PARSERS.values()
        for action in parser._actions
        if "--no-progress" in action.option_strings
    }
    assert len(helps) == 1


def test_help_is_fast_and_imports_no_torch() -> None:
    """--help parses before any heavy import: the console script answers well under a second
    (2 s here, for a loaded shared machine), and building every parser loads no torch."""
    script = Path(sys.executable).parent / "drift-train"
    command = [str(script)] if script.exists() else [sys.executable, "-m", "drift.cli.train"]
    start = time.perf_counter()
    result = subprocess.run([*command, "--help"], capture_output=True, text=True, timeout=60)
    elapsed = time.perf_counter() - start
    assert result.returncode == 0, result.stderr
    assert "drift-train --profile smoke" in result.stdout and elapsed < 2.0, elapsed
    probe = (
        "import sys\n"
        "from drift.cli import ablate, bench, data, eval, predict, report, sweep, train\n"
        "for m in (ablate, bench, data, eval, predict, report, sweep, train):\n"
        "    m.build_parser().format_help()\n"
        "print(sorted(n for n in ('torch', 'lightning', 'optuna', 'matplotlib') if n in sys.modules))\n"
    )
    loaded = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=60, cwd=REPO
    )
    assert loaded.returncode == 0, loaded.stderr
    assert loaded.stdout.strip() == "[]"
