"""The ``noisecov`` command line.

Exit codes: 0 success, 2 bad usage or input.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from . import __version__

EPILOG = """examples:
  noisecov demo                 reproduce the SYSID 2009 table (10^4 runs)
  noisecov demo --runs 1000     a quicker, noisier reproduction
  noisecov demo --json out.json also write the numbers as JSON
  noisecov demo --figure q.png  also draw the slide-17 figure (EKF vs 3-OM)

exit codes: 0 success, 2 bad usage or input"""


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from exc
    if value < 2:
        raise argparse.ArgumentTypeError(f"expected an integer >= 2, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``noisecov``."""
    parser = argparse.ArgumentParser(
        prog="noisecov",
        description="Estimate Kalman filter noise covariances Q and R from logged data.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    demo = sub.add_parser(
        "demo",
        help="reproduce the SYSID 2009 comparison table on the built-in example",
        description="Run the paper's Monte Carlo experiment (x[k+1] = 0.9 x[k] + w, z = x + v) "
        "with 3-OM and the correlation methods, and print the estimates next to the paper's "
        "numbers and the Cramér-Rao bound.",
    )
    demo.add_argument("--runs", type=_positive_int, default=10_000, help="Monte Carlo runs (10000)")
    demo.add_argument("--seed", type=int, default=2009, help="random seed (2009)")
    demo.add_argument(
        "--json", metavar="FILE", help="write the results as JSON to FILE ('-' = stdout)"
    )
    demo.add_argument("--figure", metavar="PNG", help="also draw the slide-17 figure into PNG")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``noisecov`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    if args.command == "demo":
        from ._demo import format_seed_table, plot_slide17, run_seed_experiment

        result = run_seed_experiment(n_runs=args.runs, rng=args.seed)
        if args.figure:
            try:
                result["figure"] = str(plot_slide17(args.figure, rng=args.seed))
            except OSError as exc:
                print(f"noisecov: cannot write {args.figure}: {exc}", file=sys.stderr)
                return 2
        if args.json == "-":
            json.dump(result, sys.stdout, indent=2)
            sys.stdout.write("\n")
            return 0
        print(format_seed_table(result))
        if args.json:
            try:
                with open(args.json, "w", encoding="utf-8") as handle:
                    json.dump(result, handle, indent=2)
            except OSError as exc:
                print(f"noisecov: cannot write {args.json}: {exc}", file=sys.stderr)
                return 2
        return 0
    parser.error(f"unknown command {args.command!r}")  # pragma: no cover - argparse guards this
    return 2  # pragma: no cover


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
