"""drift-predict: any registered agent (later: a checkpoint) → predictions.npz."""

from __future__ import annotations

import argparse
import sys

from drift.cli import run


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="drift-predict", description=__doc__)
    parser.add_argument(
        "--agent", required=True, help="registered agent: human, constant_velocity, pdm_closed, ..."
    )
    parser.add_argument("--scenes", required=True, help="scene cache directory")
    parser.add_argument("--out", required=True, help="predictions .npz to write")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    from drift.experiments.predict import predict_agent

    n = predict_agent(args.agent, args.scenes, args.out, progress=not args.no_progress)
    print(f"{args.out}: {n} trajectories of agent {args.agent}")
    return 0


def entry() -> None:
    sys.exit(run(main))


if __name__ == "__main__":
    entry()
