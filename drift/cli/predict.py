"""drift-predict: a registered agent or a trained run (--checkpoint RUN_DIR) → predictions.npz."""

from __future__ import annotations

import argparse
import sys

from drift.cli import add_no_progress, add_set, add_wait, make_parser, run


def build_parser() -> argparse.ArgumentParser:
    """drift-predict's arguments."""
    parser = make_parser(
        "drift-predict",
        "Plan every scene of a scene cache with a registered agent (--agent) or a run trained "
        "by drift-train (--checkpoint RUN_DIR) and write the trajectories to a predictions "
        ".npz (tokens, poses) for drift-eval; optionally also as a NAVSIM v1 submission.",
        [
            "drift-predict --agent constant_velocity --scenes data/synth/smoke-test --out cv.npz",
            "drift-predict --checkpoint runs/smoke/drift/seed_0 --scenes data/synth/smoke-test "
            "--out mean.npz --set model.aggregator.name=mean",
        ],
        note="The second needs the run of drift-train's example (drift-train --help).",
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument(
        "--agent", help="registered agent: human, constant_velocity, pdm_closed, ..."
    )
    source.add_argument("--checkpoint", help="run directory written by drift-train")
    parser.add_argument(
        "--seed", type=int, default=0, help="proposal noise seed (with --checkpoint)"
    )
    add_set(parser, "the run's config, at inference only", "model.aggregator.name=mean")
    parser.add_argument("--scenes", required=True, help="scene cache directory")
    parser.add_argument("--out", required=True, help="predictions .npz to write")
    parser.add_argument(
        "--navsim-submission",
        metavar="PKL",
        help="also write these predictions as a NAVSIM v1 leaderboard submission.pkl",
    )
    for flag in ("team-name", "authors", "email", "institution", "country"):
        parser.add_argument(
            f"--{flag}", default="", help="submission header field (with --navsim-submission)"
        )
    add_no_progress(parser)
    add_wait(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    from contextlib import ExitStack

    from drift.data.outdir import OutputLock, check_output

    outputs = [("--out", args.out)]
    if args.navsim_submission:
        outputs.append(("--navsim-submission", args.navsim_submission))
    for flag, path in outputs:  # every output checked before any is locked or any work
        check_output(path, "file", flag)
    with ExitStack() as held:
        for flag, path in outputs:
            held.enter_context(OutputLock(path, "drift-predict", args.wait, flag))
        _predict(args)
    return 0


def _predict(args: argparse.Namespace) -> None:
    if args.checkpoint:
        from drift.data.cache import SceneCache
        from drift.train.rundir import load_run_config

        # a bad run directory or scene cache is one line before torch is imported (seconds)
        load_run_config(args.checkpoint)
        SceneCache(args.scenes)
        from drift.experiments.predict import predict_checkpoint

        n = predict_checkpoint(
            args.checkpoint, args.scenes, args.out, args.seed, args.overrides,
            progress=not args.no_progress,
        )  # fmt: skip
        print(f"{args.out}: {n} trajectories of {args.checkpoint} (seed {args.seed})")
    else:
        from drift.experiments.predict import predict_agent

        n = predict_agent(args.agent, args.scenes, args.out, progress=not args.no_progress)
        print(f"{args.out}: {n} trajectories of agent {args.agent}")
    if args.navsim_submission:
        from drift.data.navsim.submission import submission_from_predictions

        header = {
            "team_name": args.team_name,
            "authors": args.authors,
            "email": args.email,
            "institution": args.institution,
            "country": args.country,
        }
        n = submission_from_predictions(args.out, args.navsim_submission, **header)
        print(f"{args.navsim_submission}: NAVSIM v1 submission of {n} trajectories")


def entry() -> None:
    sys.exit(run(main))


if __name__ == "__main__":
    entry()
