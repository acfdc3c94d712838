"""drift-eval: score predictions on a scene cache; `drift-eval golden` checks the scorer."""

from __future__ import annotations

import argparse
import sys

from drift.cli import run


def _golden_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="drift-eval golden", description="compare the scorer with official NAVSIM outputs"
    )
    parser.add_argument("--cases", required=True, help="golden JSON file (navsim-pdms-golden/1)")
    parser.add_argument(
        "--metrics",
        choices=["pdms", "epdms"],
        default=None,
        help="default: from the file's NAVSIM ref",
    )
    parser.add_argument("--tolerance", type=float, default=1e-6)
    return parser


def golden(argv: list[str]) -> int:
    from drift.scoring.golden import check_cases, format_report, load_golden

    args = _golden_parser().parse_args(argv)
    data = load_golden(args.cases)
    metrics = args.metrics or ("epdms" if data["format"].startswith("navsim-epdms") else "pdms")
    checks = check_cases(data, metrics, args.tolerance)
    print(format_report(checks))
    return 1 if any(c.mismatches() for c in checks) else 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "golden":
        return golden(argv[1:])
    from drift.errors import DriftError

    raise DriftError(
        "drift-eval needs a subcommand: golden (scoring predictions lands with the evaluation CLI)"
    )


def entry() -> None:
    sys.exit(run(main))


if __name__ == "__main__":
    entry()
