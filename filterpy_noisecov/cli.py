"""The ``noisecov`` command line.

Exit codes: 0 success, 2 bad usage or input.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from typing import Any

from . import __version__

__all__ = ["CLI_VOCABULARY_TEXT", "EPILOG", "build_parser", "main"]

EPILOG = """examples:
  noisecov estimate model.json data.csv                 Q and R by the refined CM
  noisecov estimate model.npz data.npz --json est.json  also write the result as JSON
  noisecov demo                 reproduce the SYSID 2009 table (10^4 runs)
  noisecov demo --runs 1000     a quicker, noisier reproduction
  noisecov demo --json out.json also write the numbers as JSON
  noisecov demo --figure q.png  also draw the slide-17 figure (EKF vs 3-OM)

exit codes: 0 success, 2 bad usage or input (a one-line message on stderr)

A progress bar is drawn on stderr when it is a terminal; piped output stays clean."""


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from exc
    if value < 2:
        raise argparse.ArgumentTypeError(f"expected an integer >= 2, got {value}")
    return value


def _seed(text: str) -> int:
    """A random seed: an integer >= 0 (numpy's generators refuse negative seeds)."""
    message = f"expected an integer >= 0, got {text!r}"
    try:
        value = int(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(message) from exc
    if value < 0:
        raise argparse.ArgumentTypeError(message)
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
    demo.add_argument(
        "--seed", type=_seed, default=2009, help="random seed, an integer >= 0 (2009)"
    )
    demo.add_argument(
        "--json", metavar="FILE", help="write the results as JSON to FILE ('-' = stdout)"
    )
    demo.add_argument("--figure", metavar="PNG", help="also draw the slide-17 figure into PNG")
    est = sub.add_parser(
        "estimate",
        help="estimate Q and R of a model file from a data file",
        description="Estimate Q and R. MODEL: JSON or NPZ with F, H and optional G, B, D, dt, "
        "Q0, R0 (starting guesses, identity by default) or filter_gain (one CM pass with that "
        "gain). DATA: CSV (output columns, then known-input columns; optional header), NPY "
        "(outputs) or NPZ (z, optional u), time-first.",
    )
    est.add_argument("model", help="model file (.json or .npz)")
    est.add_argument("data", help="data file (.csv, .npy or .npz)")
    from .estimators._registry import get, methods

    names = methods()
    est.add_argument(
        "--method",
        choices=names,
        default="cm",
        help="estimator (cm): " + "; ".join(f"{m}: {get(m).description}" for m in names),
    )
    est.add_argument(
        "--q-structure", default="full", choices=("full", "diagonal"), help="Q structure"
    )
    est.add_argument(
        "--r-structure", default="full", choices=("full", "diagonal"), help="R structure"
    )
    _add_stream_flags(est)
    _add_option_flags(est)
    est.add_argument(
        "--json", metavar="FILE", help="write the result as JSON to FILE ('-' = stdout)"
    )
    return parser


def _add_stream_flags(parser: argparse.ArgumentParser) -> None:
    """``--stream`` and ``--chunk-rows``: logs larger than memory."""
    parser.add_argument(
        "--stream",
        action="store_true",
        help="read an .npy file in chunks (memory-mapped) instead of whole: for logs larger "
        "than memory (CM, one pass with the model file's filter_gain or the gain of Q0, R0); "
        "a .zarr store always streams, and so does an .npy file over 2 GiB",
    )
    parser.add_argument(
        "--chunk-rows",
        type=_positive_int,
        default=None,
        help="rows per chunk when streaming (262144)",
    )


def _add_option_flags(parser: argparse.ArgumentParser) -> None:
    """One flag per option that a registered method marks for the command line.

    Defaults are left out (argparse.SUPPRESS): an option not given keeps the
    method's own default, and one given for a method that does not take it is
    refused when the options are built.
    """
    import dataclasses

    from .estimators._registry import get, methods

    specs: dict[str, list[tuple[str, Any]]] = {}
    for method in methods():
        for f in dataclasses.fields(get(method).options):
            if "cli" in f.metadata:
                specs.setdefault(f.name, []).append((method, f.metadata["cli"]))
    for name, owners in specs.items():
        parser.add_argument(
            "--" + name.replace("_", "-"),
            dest=name,
            type=_flag_type(owners[0][1]["type"]),
            default=argparse.SUPPRESS,
            help="; ".join(f"{spec['help']} [{method}]" for method, spec in owners),
        )


def _flag_type(parse: Callable[[str], Any]) -> Callable[[str], Any]:
    """An option's parser, with its errors turned into argparse's (exit 2, one line)."""

    def wrapped(text: str) -> Any:
        try:
            return parse(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from exc

    return wrapped


#: How the fixes of an unidentifiable structure are spelled for the command line.
CLI_VOCABULARY_TEXT: dict[str, Any] = {
    "more_lags": "more lags (--n-lags {n_lags})",
    "diagonal": "a diagonal {symbol} (--{lower}-structure diagonal)",
    "diagonal_both": "diagonal Q and R (--q-structure diagonal --r-structure diagonal)",
    "drop_inputs": "a G with one column fewer in the model file ({names})",
    "fix": "{names} fixed at {values} (not available from the command line: use the Python API "
    "with a NaN-pattern structure)",
    "known": "{symbol} known (not available from the command line: use the Python API)",
}


def _estimate_command(args: argparse.Namespace) -> int:
    import dataclasses

    import numpy as np

    from ._files import read_data, read_model
    from ._identifiability import Vocabulary
    from ._model import NoiseStructure
    from .adapters._common import run_for_tuning
    from .estimators._registry import Data, get, make_options, methods
    from .exceptions import ModelError, NoiseCovError

    flags = {f.name for m in methods() for f in dataclasses.fields(get(m).options)}
    options = {k: v for k, v in vars(args).items() if k in flags}
    if _streams(args):
        return _stream_command(args, options)
    z = None
    try:
        model, extras = read_model(args.model)
        z, u = read_data(args.data, model)
        structure = NoiseStructure(Q=args.q_structure, R=args.r_structure)
        if "filter_gain" in extras:  # one pass of the method with that gain, as estimate() does
            if args.method != "cm":
                raise ModelError(
                    f"{args.model} gives a filter_gain, which only the correlation method uses; "
                    f"--method {args.method} starts from Q0 and R0: replace filter_gain by them."
                )
            steering = sorted({"max_iterations", "tolerance"} & set(options))
            if steering:
                flags_text = " and ".join("--" + name.replace("_", "-") for name in steering)
                raise ModelError(
                    f"{flags_text} steer(s) the refinement, which a filter_gain in {args.model} "
                    "turns off (one pass with that gain); remove them, or replace filter_gain "
                    "by Q0 and R0 in the model file."
                )
            given = options | {"filter_gain": extras["filter_gain"], "structure": structure}
            est = get("cm").run(model, Data(z, u), make_options("cm", given))
        else:
            est = run_for_tuning(
                model,
                z,
                args.method,
                Q0=extras.get("Q0", np.eye(model.n_noise)),
                R0=extras.get("R0", np.eye(model.n_outputs)),
                structure=structure,
                inputs=u,
                x0=None,
                P0=None,
                options=options,
                vocabulary=Vocabulary(**CLI_VOCABULARY_TEXT),
            )
    except NoiseCovError as exc:
        hint = ""
        if z is not None and np.isnan(z).any() and "missing" in str(exc):
            hint = f" (the data file has {int(np.isnan(z).sum())} missing value(s); --method mle)"
        print(f"noisecov: {exc}{hint}", file=sys.stderr)
        return 2
    text, payload = est.summary(), est.to_dict()
    observed = _observed_line(z)
    if observed is not None:  # only with gaps: gap-free output stays as it was
        text = observed[0] + "\n" + text
        payload = {**payload, "data": observed[1]}
    return _emit(text, payload, args.json)


def _streams(args: argparse.Namespace) -> bool:
    """Whether the data file is streamed: a Zarr store, ``--stream``, or an NPY over the
    in-memory limit."""
    from pathlib import Path

    from ._files import MAX_DATA_BYTES

    p = Path(args.data)
    if p.suffix.lower() == ".zarr":
        return True
    if p.suffix.lower() != ".npy":
        if args.stream:
            return True  # refused with the formats that stream
        return False
    return bool(args.stream) or (p.is_file() and p.stat().st_size > MAX_DATA_BYTES)


def _stream_command(args: argparse.Namespace, options: dict[str, Any]) -> int:
    """``noisecov estimate`` on a log streamed from disk (CM, one pass)."""
    import numpy as np

    from ._files import read_model
    from ._gain import steady_state_gain
    from ._model import NoiseStructure
    from ._stream_files import DEFAULT_CHUNK_ROWS, open_streamed_log, streamed_cm
    from .exceptions import ModelError, NoiseCovError

    try:
        if not args.data.lower().endswith((".npy", ".zarr")):
            raise ModelError(
                f"--stream reads .npy files (memory-mapped) and .zarr stores; {args.data} is "
                "neither: convert it (numpy.save) or drop --stream."
            )
        if args.method != "cm":
            raise ModelError(
                f"a streamed log is estimated by the correlation method (its statistics add up "
                f"over chunks); --method {args.method} needs the whole log in memory."
            )
        unsupported = sorted(set(options) - {"n_lags", "burn_in"})
        if unsupported:
            flags_text = ", ".join("--" + name.replace("_", "-") for name in unsupported)
            raise ModelError(
                f"{flags_text} do(es) not apply to a streamed log (one CM pass with a fixed "
                "gain; refining would re-read the file per iteration): remove them, or put a "
                "filter_gain from an earlier estimate in the model file."
            )
        model, extras = read_model(args.model)
        log = open_streamed_log(args.data, model)
        if "filter_gain" in extras:
            gain, source = extras["filter_gain"], "the model file's filter_gain"
        else:
            Q0 = extras.get("Q0", np.eye(model.n_noise))
            R0 = extras.get("R0", np.eye(model.n_outputs))
            gain, source = steady_state_gain(model, Q0, R0).filter_gain, "the gain of Q0, R0"
        est = streamed_cm(
            model,
            log,
            gain,
            structure=NoiseStructure(Q=args.q_structure, R=args.r_structure),
            n_lags=options.get("n_lags"),
            burn_in=options.get("burn_in"),
            chunk_rows=args.chunk_rows or DEFAULT_CHUNK_ROWS,
            progress=_progress_bar if sys.stderr.isatty() else None,
        )
    except NoiseCovError as exc:
        print(f"noisecov: {exc}", file=sys.stderr)
        return 2
    text = f"data: {log.n_samples} samples streamed from {args.data}; one CM pass with {source}"
    payload = {**est.to_dict(), "data": {"n_samples": log.n_samples, "streamed": True}}
    return _emit(text + "\n" + est.summary(), payload, args.json)


def _observed_line(z: Any) -> tuple[str, dict[str, int]] | None:
    """With missing measurements (NaN): a line and a JSON entry counting what was observed."""
    import numpy as np

    missing = np.isnan(z)
    if not missing.any():
        return None
    counts = {
        "n_samples": int(z.shape[-2]),
        "n_outputs": int(z.shape[-1]),
        "n_values": int(z.size),
        "n_observed": int(z.size - missing.sum()),
        "n_missing": int(missing.sum()),
        "n_samples_fully_missing": int(np.all(missing, axis=-1).sum()),
    }
    runs = f" in {z.shape[0]} runs" if z.ndim == 3 else ""
    text = (
        f"data: {counts['n_observed']} of {counts['n_values']} measured values observed "
        f"({counts['n_missing']} missing; {counts['n_samples_fully_missing']} of "
        f"{z.size // z.shape[-1]} samples missing entirely{runs})"
    )
    return text, counts


def _progress_bar(done: int, total: int, label: str) -> None:
    """A one-line progress bar on stderr (only used when stderr is a terminal)."""
    width = 30
    filled = width * done // max(total, 1)
    end = "\n" if done >= total else ""
    sys.stderr.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total} {label:<20}{end}")
    sys.stderr.flush()


def _emit(text: str, payload: object, json_path: str | None) -> int:
    """Print ``text`` (or, with ``--json -``, only the JSON) and write ``--json FILE``."""
    if json_path == "-":
        json.dump(payload, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    print(text)
    if json_path:
        try:
            with open(json_path, "w", encoding="utf-8") as handle:
                json.dump(payload, handle, indent=2)
        except OSError as exc:
            print(f"noisecov: cannot write {json_path}: {exc}", file=sys.stderr)
            return 2
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``noisecov`` console script."""
    try:
        return _main(argv)
    except BrokenPipeError:  # e.g. `noisecov demo --json - | head`: the reader left early
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    if args.command == "estimate":
        return _estimate_command(args)
    if args.command == "demo":
        from ._demo import format_seed_table, plot_slide17, run_seed_experiment

        result = run_seed_experiment(
            n_runs=args.runs, rng=args.seed, progress=_progress_bar if sys.stderr.isatty() else None
        )
        if args.figure:
            try:
                result["figure"] = str(plot_slide17(args.figure, rng=args.seed))
            except OSError as exc:
                print(f"noisecov: cannot write {args.figure}: {exc}", file=sys.stderr)
                return 2
        return _emit(format_seed_table(result), result, args.json)
    parser.error(f"unknown command {args.command!r}")  # pragma: no cover - argparse guards this
    return 2  # pragma: no cover


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
