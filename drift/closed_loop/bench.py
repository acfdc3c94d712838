"""``drift-bench closed-loop``: closed-loop episodes per minute (issue 18 item 5).

Runs drift-sim's library function (drift/closed_loop/run.py) on ``episodes`` scenes of a cache
(the first, or spread over it: ``select``, run.SELECTIONS) into a temporary folder, in
``workers`` processes, and reports the wall time,
episodes per minute and the median seconds of one episode (each episode's own ``wall_s``:
re-simulating its log, the planner, tracking, rendering and scoring), with the machine.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np


def bench_closed_loop(scenes_dir: str | Path, planner: str = "constant_velocity",
                      episodes: int = 4, seconds: float = 15.0, mode: str = "reactive",
                      workers: int = 1, select: str = "first") -> dict[str, Any]:  # fmt: skip
    """The benchmark's report (module docstring)."""
    from drift.closed_loop.run import EPISODES, run_closed_loop
    from drift.scoring.bench import machine

    with tempfile.TemporaryDirectory(prefix="drift-bench-cl-") as tmp:
        start = time.perf_counter()
        summary = run_closed_loop(scenes_dir, planner, tmp, mode, seconds, workers=workers,
                                  limit=episodes, progress=False, select=select)  # fmt: skip
        wall = time.perf_counter() - start
        per_episode = [json.loads(p.read_text())["wall_s"]
                       for p in sorted((Path(tmp) / EPISODES).glob("*.json"))]  # fmt: skip
    return {
        "benchmark": "closed-loop", "scenes": str(scenes_dir), "planner": planner, "mode": mode,
        "select": select,
        "seconds": seconds, "episodes": summary["episodes"], "workers": workers,
        "wall_s": wall, "episodes_per_minute": 60.0 * summary["episodes"] / wall,
        "episode_median_s": float(np.median(per_episode)) if per_episode else None,
        "machine": machine(),
    }  # fmt: skip


def format_closed_loop(report: dict[str, Any]) -> str:
    m = report["machine"]
    return (f"closed loop, {report['planner']} ({report['mode']}), {report['episodes']} "
            f"episodes ({report.get('select', 'first')} scenes) "
            f"of {report['seconds']:g} s in {report['workers']} process(es): "
            f"{report['episodes_per_minute']:.1f} episodes/min ({report['wall_s']:.1f} s wall; "
            f"one episode median {report['episode_median_s']:.2f} s) on "
            f"{m.get('cpu_model') or m.get('processor')} ({m.get('usable_cpus')} usable CPUs)")  # fmt: skip
