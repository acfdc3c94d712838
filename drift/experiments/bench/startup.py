"""How soon each console script answers (``drift-bench startup``; issue 15 goal 5).

Every command of pyproject.toml ``[project.scripts]`` is started in fresh subprocesses, as a
user starts it: once with ``--help`` (target: within 1 s) and once with a first cheap call
(target: within 2 s). A first call is a mistake the command must refuse in one line with exit
2 before any work (a missing scene cache, run, grid, study or profile), or with ``--scenes
DIR`` a real ``drift-data info DIR``. Each is timed ``repeats`` times; the table shows the
median, the targets and the machine. What a command imports before it answers is what these
figures measure: torch, Lightning, Optuna or matplotlib only once the work needs them.

A call that exits with another status than expected (a traceback, a changed message path)
is reported as wrong: the figure would not be the one this benchmark means.
"""

from __future__ import annotations

import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

HELP_TARGET_S = 1.0  # issue 15 goal 5: --help within 1 s
CALL_TARGET_S = 2.0  # issue 15 goal 5: every command answers within 2 s
MISSING = "{tmp}/missing"  # a path that does not exist: each command refuses it in one line
GRID = "name: startup\ncells:\n  - {name: full}\n"  # {tmp}/grid.yaml: a valid one-cell grid


@dataclass(frozen=True)
class Case:
    """One console script: its module and a first cheap call (arguments, expected exit)."""

    command: str  # the console script (pyproject.toml [project.scripts])
    module: str  # its module (``python -m`` when the script is not installed)
    call: tuple[str, ...]  # the first call's arguments; {tmp}: a scratch folder
    expect: int  # the first call's exit status (2: a one-line refusal)
    help: bool = True  # time --help too (once per command)
    # refused before torch is imported (tests/test_imports.py checks it); False: the check
    # needs torch (a config is validated against the components' classes)
    before_torch: bool = True


CASES = (
    Case("drift-data", "drift.cli.data", ("info", MISSING), 2),
    Case("drift-train", "drift.cli.train",
         ("--profile", "smoke", "--scenes", MISSING, "--out", "{tmp}/train"), 2),
    Case("drift-train", "drift.cli.train",
         ("--profile", "smoke", "--set", "model.missing=1", "--out", "{tmp}/train"), 2,
         help=False, before_torch=False),
    Case("drift-predict", "drift.cli.predict",
         ("--checkpoint", MISSING, "--scenes", MISSING, "--out", "{tmp}/p.npz"), 2),
    Case("drift-predict", "drift.cli.predict",
         ("--agent", "constant_velocity", "--scenes", MISSING, "--out", "{tmp}/p.npz"), 2,
         help=False),
    Case("drift-eval", "drift.cli.eval",
         ("--scenes", MISSING, "--predictions", "{tmp}/p.npz", "--out", "{tmp}/eval"), 2),
    Case("drift-ablate", "drift.cli.ablate",
         ("--grid", "{tmp}/missing.yaml", "--runs", "{tmp}/runs", "--reports", "{tmp}/rep"), 2),
    Case("drift-ablate", "drift.cli.ablate",
         ("--grid", "{tmp}/grid.yaml", "--profile", "smoke", "--train-scenes", MISSING,
          "--test-scenes", MISSING, "--runs", "{tmp}/runs", "--no-report"), 2, help=False),
    Case("drift-sweep", "drift.cli.sweep",
         ("best", "--study", "missing", "--storage", "journal:{tmp}/missing.journal",
          "--runs", "{tmp}/runs"), 2),
    Case("drift-report", "drift.cli.report", ("--runs", MISSING, "--out", "{tmp}/rep"), 2),
    Case("drift-bench", "drift.cli.bench", ("latency", "--profile", "missing"), 2),
    Case("drift-sim", "drift.cli.sim",
         ("--scenes", MISSING, "--planner", "constant_velocity", "--out", "{tmp}/sim"), 2),
)  # fmt: skip


def cases(scenes: str | None = None, commands: list[str] | None = None) -> list[Case]:
    """The cases to time: all, or those of ``commands``; ``scenes`` makes drift-data's first
    call a real ``drift-data info`` of that cache."""
    from drift.errors import DriftError

    chosen = list(CASES)
    if commands:
        known = list(dict.fromkeys(c.command for c in CASES))
        unknown = sorted(set(commands) - set(known))
        if unknown:
            raise DriftError(f"--commands {','.join(unknown)}: valid are {', '.join(known)}")
        chosen = [c for c in chosen if c.command in commands]
    if scenes is not None:
        if not (Path(scenes) / "manifest.json").exists():
            raise DriftError(f"--scenes {scenes}: not a scene cache, no manifest.json")
        chosen = [
            Case(c.command, c.module, ("info", str(scenes)), 0) if c.command == "drift-data" else c
            for c in chosen
        ]
    return chosen


def prepare_scratch(tmp: str | Path) -> None:
    """What the calls read from ``{tmp}``: a valid grid (so drift-ablate gets to its caches)."""
    (Path(tmp) / "grid.yaml").write_text(GRID)


def launcher(case: Case) -> list[str]:
    """The command line that starts ``case``: the installed console script beside this
    Python (what a user types), else ``python -m`` its module."""
    script = Path(sys.executable).parent / case.command
    if script.exists():
        return [str(script)]
    found = shutil.which(case.command)
    if found and Path(found).resolve().parent == Path(sys.executable).resolve().parent:
        return [found]
    return [sys.executable, "-m", case.module]


def time_once(argv: list[str], expect: int) -> tuple[float, str | None]:
    """Seconds from start to exit of one fresh process, and a problem (None: as expected)."""
    start = time.perf_counter()
    done = subprocess.run(argv, capture_output=True, text=True, timeout=600)
    elapsed = time.perf_counter() - start
    if done.returncode == expect:
        return elapsed, None
    tail = (done.stderr.strip() or done.stdout.strip()).splitlines()[-1:] or [""]
    return elapsed, f"exit {done.returncode}, expected {expect}: {tail[0][:120]}"


def run_startup(
    repeats: int = 5, scenes: str | None = None, commands: list[str] | None = None
) -> dict[str, Any]:
    """Time --help and the first call of each case ``repeats`` times in fresh processes."""
    from drift.errors import DriftError

    if repeats < 1:
        raise DriftError(f"--repeats {repeats}: at least 1")
    chosen = cases(scenes, commands)  # a bad --commands / --scenes before any timing
    rows = []
    load_before = os.getloadavg() if hasattr(os, "getloadavg") else None
    with tempfile.TemporaryDirectory(prefix="drift-startup-") as tmp:
        prepare_scratch(tmp)
        for case in chosen:
            base = launcher(case)
            call = [*base, *(a.format(tmp=tmp) for a in case.call)]
            helps: list[float] = []
            calls: list[float] = []
            problems: list[str] = []
            timed = [(base + ["--help"], 0, helps)] if case.help else []
            timed.append((call, case.expect, calls))
            for _ in range(repeats):  # interleaved: a load spike hits both alike
                for argv, expect, times in timed:
                    seconds, problem = time_once(argv, expect)
                    times.append(seconds)
                    if problem and problem not in problems:
                        problems.append(problem)
            rows.append({
                "command": case.command,
                "call": " ".join([case.command, *case.call]).replace("{tmp}", "TMP"),
                "help_s": statistics.median(helps) if helps else None,
                "call_s": statistics.median(calls),
                "help_all_s": helps,
                "call_all_s": calls,
                "launcher": "script" if base[0] != sys.executable else "python -m",
                "problems": problems,
            })  # fmt: skip
    from drift.scoring.bench import machine  # numpy, scipy: after the timings, not before a refusal

    return {
        "benchmark": "drift-startup-v1",
        "repeats": repeats,
        "targets_s": {"help": HELP_TARGET_S, "call": CALL_TARGET_S},
        "rows": rows,
        "machine": machine(),
        "load_average_before": load_before,
        "environment": {"cwd": os.getcwd()},
    }


def format_startup(report: dict[str, Any]) -> str:
    """The table: command, median --help and first-call seconds, over-target marks."""
    targets = report["targets_s"]
    head = (
        f"startup: median of {report['repeats']} fresh processes; targets --help "
        f"<= {targets['help']:.0f} s, first call <= {targets['call']:.0f} s (* over)"
    )
    width = max(len(r["call"]) for r in report["rows"]) if report["rows"] else 10
    lines = [head, f"{'command':<14} {'--help s':>9} {'call s':>8}  first call", "-" * (35 + width)]
    for r in report["rows"]:
        if r["help_s"] is None:
            help_text = f"{'-':>8} "
        else:
            help_text = f"{r['help_s']:>8.2f}" + ("*" if r["help_s"] > targets["help"] else " ")
        call_mark = "*" if r["call_s"] > targets["call"] else " "
        lines.append(f"{r['command']:<14} {help_text} {r['call_s']:>7.2f}{call_mark}  {r['call']}")
        lines += [f"{'':<14} WRONG: {p}" for p in r["problems"]]
    m = report["machine"]
    loads = [report.get("load_average_before"), m.get("load_average")]
    load_text = " -> ".join(
        ", ".join(f"{x:.2f}" for x in load) if load else "n/a" for load in loads
    )
    lines.append(
        f"machine: {m.get('cpu_model') or m.get('processor')}, {m.get('usable_cpus')} usable "
        f"of {m.get('cpu_count')} CPUs, load average (1, 5, 15 min) before -> after "
        f"{load_text}, Python {m.get('python')}"
    )
    return "\n".join(lines)


def wrong(report: dict[str, Any]) -> bool:
    """Whether any call exited with another status than expected."""
    return any(r["problems"] for r in report["rows"])


def startup_command(
    repeats: int, scenes: str | None, commands: str | None, json_out: str | None
) -> int:
    """``drift-bench startup``: time, print the table, write the JSON; exit 1 if a call was
    wrong (``commands``: a comma list of console scripts, None for all)."""
    from drift.data.outdir import check_output

    if json_out:
        check_output(json_out, "file", "--json")
    chosen = [c.strip() for c in commands.split(",") if c.strip()] if commands else None
    report = run_startup(repeats, scenes, chosen)
    print(format_startup(report))
    if json_out:
        from drift.data.atomic import atomic_write_json

        atomic_write_json(json_out, report)
        print(f"wrote {json_out}")
    return 1 if wrong(report) else 0
