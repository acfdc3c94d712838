"""drift-sim: drive a planner closed loop in SUMO on every scene of an embedded cache (issue 18).

Each scene's simulation is re-run as it was built, the planner takes over the ego at the
scene's time and drives for --seconds (default 15), replanning every 0.5 s (--decision-hz 2,
NAVSIM's; 10 replans every step, as nuPlan's closed loop); the others react
(--mode reactive) or follow the original simulation (--mode log-replay). Per-episode metrics go
to OUT/episodes/, the table to OUT/episodes.csv, means and intervals to OUT/summary.json
(docs/closed_loop.md). A killed run continues at the first missing episode.
With --figures N, OUT/figures/episodes.png draws N episodes (worst, median, best score) as
BEV strips of the driven path, the plans and the traffic (drift/closed_loop/figures.py).
"""

from __future__ import annotations

import argparse
import sys

from drift.cli import add_executor, add_no_progress, add_set, make_parser, run
from drift.errors import DriftError


def build_parser() -> argparse.ArgumentParser:
    """drift-sim's arguments."""
    parser = make_parser(
        "drift-sim",
        __doc__,
        [
            "drift-sim --scenes data/synth/smoke-test --planner constant_velocity --out runs/cl/cv",
            "drift-sim --scenes data/synth/smoke-test --planner pdm_closed --mode log-replay "
            "--out runs/cl/pdm --workers 2",
            "drift-sim --scenes data/synth/test --planner checkpoint:runs/drift/seed_0 "
            "--out runs/cl/drift",
        ],
        note="Planners: logged_human, pdm_closed (live, privileged), any registered agent, or "
        "checkpoint:<run dir>.",
    )
    parser.add_argument("--scenes", required=True, help="embedded (synth) scene cache directory")
    parser.add_argument("--planner", required=True,
                        help="logged_human, pdm_closed, a registered agent or checkpoint:DIR")  # fmt: skip
    parser.add_argument("--mode", default="reactive", choices=("reactive", "log-replay"),
                        help="the other agents react to the ego (SUMO), or replay the log")  # fmt: skip
    parser.add_argument("--seconds", type=float, default=15.0, help="episode length")
    parser.add_argument("--tracker", default=None, choices=("lqr", "perfect"),
                        help="how plans are driven: the scorer's LQR and bicycle, or perfect "
                             "tracking along the plan (default: lqr; log playback for "
                             "logged_human)")  # fmt: skip
    parser.add_argument("--decision-hz", type=float, default=2.0, choices=(2.0, 5.0, 10.0),
                        help="how often the planner is asked; between two decisions its plan "
                             "is tracked (2: NAVSIM's 0.5 s; 10: every 0.1 s step, as nuPlan)")  # fmt: skip
    parser.add_argument("--seed", type=int, default=0, help="a checkpoint's proposal noise")
    parser.add_argument("--limit", type=int, default=None, help="N scenes only (see --select)")
    parser.add_argument("--select", default="first", choices=("first", "spread"),
                        help="with --limit: the cache's first N scenes, or N spread evenly over "
                             "it (every len/N-th: each network keeps its share)")  # fmt: skip
    parser.add_argument("--out", required=True, help="output folder (resumes if interrupted)")
    parser.add_argument("--workers", type=int, default=1, help="episode processes, at least 1")
    parser.add_argument("--figures", type=int, default=0, metavar="N",
                        help="after the run, draw N episodes to OUT/figures/episodes.png")  # fmt: skip
    add_set(parser, "a checkpoint's inference", "model.aggregator.name=mean")
    add_executor(parser)
    add_no_progress(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from drift.cli import executor_from_args
    from drift.closed_loop.run import run_closed_loop
    from drift.data.workers import check_workers
    from drift.executors.parallel import using

    check_workers(args.workers)
    if args.figures < 0:
        raise DriftError(f"--figures {args.figures}: need a count of episodes, 0 or more")
    executor_overrides = [o for o in args.overrides if o.strip().startswith("executor.")]
    planner_overrides = [o for o in args.overrides if not o.strip().startswith("executor.")]
    args.overrides = executor_overrides
    with using(executor_from_args(args, only=True)):
        summary = run_closed_loop(
            args.scenes, args.planner, args.out, args.mode, args.seconds, args.seed,
            planner_overrides, args.workers, args.limit, progress=not args.no_progress,
            tracker=args.tracker, decision_hz=args.decision_hz, select=args.select,
        )  # fmt: skip
    if args.figures > 0:
        from pathlib import Path

        from drift.closed_loop.figures import episode_figure, pick_episodes

        png = Path(args.out) / "figures" / "episodes.png"
        episode_figure(args.scenes, args.out, pick_episodes(args.out, args.figures), png,
                       title=f"{args.planner} ({args.mode}): worst to best score")  # fmt: skip
        print(f"figure: {png}")
    score = summary["score"]
    low, high = score["ci95"]
    print(f"{args.planner} ({args.mode}, {summary['episodes']} episodes of {args.seconds:g} s): "
          f"closed-loop score {score['mean']:.3f} [{low:.3f}, {high:.3f}], infraction rate "
          f"{summary['infraction_rate']['mean']:.2f}; {args.out}/summary.json")  # fmt: skip
    return 0


def entry() -> None:
    sys.exit(run(main))


if __name__ == "__main__":
    entry()
