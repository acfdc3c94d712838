"""drift-predict: a registered agent or a trained run (--checkpoint RUN_DIR) → predictions.npz."""

from __future__ import annotations

import argparse
import sys

from drift.cli import add_wait, run


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="drift-predict", description=__doc__)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument(
        "--agent", help="registered agent: human, constant_velocity, pdm_closed, ..."
    )
    source.add_argument("--checkpoint", help="run directory written by drift-train")
    parser.add_argument("--seed", type=int, default=0, help="proposal noise seed (checkpoints)")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="inference-only config change, e.g. model.aggregator.name=mean",
    )
    parser.add_argument("--scenes", required=True, help="scene cache directory")
    parser.add_argument("--out", required=True, help="predictions .npz to write")
    parser.add_argument(
        "--navsim-submission",
        metavar="PKL",
        help="also write these predictions as a NAVSIM v1 leaderboard submission.pkl",
    )
    for flag in ("team-name", "authors", "email", "institution", "country"):
        parser.add_argument(
            f"--{flag}", default="", help="submission header (with --navsim-submission)"
        )
    parser.add_argument("--no-progress", action="store_true")
    add_wait(parser)
    args = parser.parse_args(argv)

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
