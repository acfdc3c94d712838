"""drift-eval: score predictions on a scene cache; `drift-eval golden` checks the scorer."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from drift.cli import add_executor, add_no_progress, add_wait, make_parser, run

GOLDEN_V1 = "tests/data/golden/golden_v1.json"  # 59 cases of official NAVSIM v1.1 outputs


def build_golden_parser() -> argparse.ArgumentParser:
    """drift-eval golden's arguments."""
    parser = make_parser(
        "drift-eval golden",
        "Compare the scorer with official NAVSIM outputs: score each golden case (a scene and "
        "a trajectory with NAVSIM's own sub-scores) and report every mismatch beyond the "
        "tolerance. Exit 1 on a mismatch.",
        f"drift-eval golden --cases {GOLDEN_V1}",
        note="tests/data/golden/golden_v2.json holds the v2.2 (EPDMS) cases.",
    )
    parser.add_argument(
        "--cases", required=True,
        help="golden JSON file (format navsim-pdms-golden/1 or navsim-epdms-golden/1)",
    )  # fmt: skip
    parser.add_argument(
        "--metrics", choices=["pdms", "epdms"], default=None,
        help="metric to check (default: from the file's format)",
    )  # fmt: skip
    parser.add_argument(
        "--tolerance", type=float, default=1e-6, help="largest accepted absolute difference"
    )
    return parser


def golden(argv: list[str]) -> int:
    args = build_golden_parser().parse_args(argv)
    from drift.scoring.golden import check_cases, format_report, load_golden

    data = load_golden(args.cases)
    metrics = args.metrics or ("epdms" if data["format"].startswith("navsim-epdms") else "pdms")
    checks = check_cases(data, metrics, args.tolerance)
    print(format_report(checks))
    return 1 if any(c.mismatches() for c in checks) else 0


def build_parser() -> argparse.ArgumentParser:
    """drift-eval's arguments (``drift-eval golden`` has its own: build_golden_parser)."""
    parser = make_parser(
        "drift-eval",
        "Score predictions on a scene cache with PDMS (NAVSIM v1) and EPDMS (v2): per-scene "
        "scores to scores_<metric>.csv, the totals with 95 % confidence intervals to "
        "summary.json. `drift-eval golden --help`: check the scorer against NAVSIM's outputs.",
        [
            "drift-predict --agent constant_velocity --scenes data/synth/smoke-test --out cv.npz",
            "drift-eval --scenes data/synth/smoke-test --predictions cv.npz --out runs/cv/scores "
            "--workers 2",
            "drift-eval --scenes data/synth/smoke-test --predictions cv.npz --out runs/cv/scores "
            "--executor ray --set executor.ray.address=head:6379",
        ],
        note="--executor ray scores chunks of scenes as Ray tasks, --executor slurm as a SLURM "
        "job array; the scores are those of a local run.",
    )
    parser.add_argument("--scenes", required=True, help="scene cache directory")
    parser.add_argument(
        "--predictions",
        required=True,
        help="predictions .npz (tokens, poses) or a NAVSIM v1 submission .pkl",
    )
    parser.add_argument(
        "--submission-entry",
        type=int,
        default=None,
        metavar="K",
        help="prediction set K of a multi-seed .pkl submission (default: 0)",
    )
    parser.add_argument(
        "--out", required=True, help="directory for scores_<metric>.csv and summary.json"
    )
    parser.add_argument("--metrics", default="pdms,epdms", help="comma list of pdms, epdms")
    parser.add_argument(
        "--workers", type=int, default=1,
        help="scoring processes, at least 1 (local; on ray / slurm the cluster decides)",
    )  # fmt: skip
    parser.add_argument(
        "--allow-missing",
        action="store_true",
        help="score scenes without a prediction as NAVSIM does (valid = False, 0)",
    )
    parser.add_argument(
        "--reference",
        action="store_true",
        help="score one scene at a time on the reference path (slow; same answer)",
    )
    parser.add_argument(
        "--proposals",
        action="store_true",
        help="also diagnose the file's K proposals, each scored as the plan (PDMS, EPDMS, fast "
        "scorer): proposals.csv (per scene: final, oracle best-of-K, mean, median, random "
        "proposal, diversity, min-ADE/FDE, prior coverage, collapse, hull) and "
        "proposals_summary.json (means with 95%% CIs, aggregation gap) in --out",
    )
    parser.add_argument(
        "--no-prior",
        action="store_true",
        help="with --proposals: skip the prior-set coverage (no prior is computed)",
    )
    add_executor(parser, with_set=True)
    add_no_progress(parser)
    add_wait(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "golden":
        return golden(argv[1:])
    args = build_parser().parse_args(argv)  # --help and bad flags before any import below
    from drift.cli import executor_from_args
    from drift.data.cache import SceneCache
    from drift.data.navsim.submission import load_any_predictions
    from drift.data.outdir import output
    from drift.data.workers import check_workers
    from drift.errors import DriftError
    from drift.executors.parallel import using
    from drift.scoring.evaluate import evaluate, write_scores
    from drift.scoring.proposals import (
        FILES,
        load_proposal_predictions,
        proposal_diagnostics,
        proposal_line,
    )

    metrics = tuple(m.strip() for m in args.metrics.split(",") if m.strip())
    if not metrics or set(metrics) - {"pdms", "epdms"}:
        raise DriftError(f"--metrics {args.metrics!r}: choose from pdms, epdms (comma separated)")
    check_workers(args.workers)
    executor = executor_from_args(args, only=True)  # no profile: cpu's executor.* and --set
    if args.no_prior and not args.proposals:
        raise DriftError("--no-prior applies to --proposals only; add --proposals or drop it")
    if args.proposals:
        load_proposal_predictions(args.predictions)  # refused before any scoring
    # checked and locked before the scoring: one run per --out, never a failed write at the end
    with output(args.out, "dir", "drift-eval", args.wait), using(executor):
        cache = SceneCache(args.scenes)
        predictions = load_any_predictions(args.predictions, args.submission_entry)
        results = evaluate(
            args.scenes,
            predictions,
            metrics,
            args.workers,
            args.allow_missing,
            not args.no_progress,
            "reference" if args.reference else "fast",
        )
        meta = {
            "scenes_dir": str(args.scenes),
            "split": cache.split,
            "content_hash": cache.content_hash,
            "predictions": str(args.predictions),
        }
        if args.submission_entry is not None:
            meta["submission_entry"] = args.submission_entry
        summary = write_scores(args.out, results, meta)
        if not args.proposals:
            for name in FILES:  # an earlier --proposals run's: one run's files per --out
                (Path(args.out) / name).unlink(missing_ok=True)
        else:
            diagnosed = proposal_diagnostics(
                args.scenes, args.predictions, args.out, not args.no_prior, args.workers,
                not args.no_progress,
            )  # fmt: skip
    for name in metrics:
        s = summary[name]
        low, high = s["score_ci95"]
        subs = " ".join(f"{k}={v:.3f}" for k, v in s["submetrics"].items())
        print(
            f"{name.upper()} {s['score']:.4f} (95% CI {low:.4f}-{high:.4f}) on {s['scenes']} scenes; {subs}"
        )
    if args.proposals:
        print(proposal_line(diagnosed))
    return 0


def entry() -> None:
    sys.exit(run(main))


if __name__ == "__main__":
    entry()
