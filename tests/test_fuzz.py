"""Fuzz tests: ``estimate`` (cm, threeom, ekf), ``tune`` and the CLI over wild inputs.

Every drawn example (a standalone snippet, see ``tests/fuzz_strategies.py``) must end in
one of two ways:

* a documented error: a :class:`~filterpy_noisecov.exceptions.NoiseCovError` subclass
  (for the CLI: exit code 2 and exactly one stderr line starting with ``noisecov: ``);
* a result whose ``Q`` and ``R`` are finite, symmetric and PSD (eigenvalues
  ``>= -1e-9 * max|entry|``) and of the model's sizes.

In both cases no ``RuntimeWarning`` (overflow, invalid value, divide by zero, numpy's
``ComplexWarning``, scipy's ``LinAlgWarning``...) may escape; documented
:class:`~filterpy_noisecov.exceptions.NoiseCovWarning` s are fine and counted. Two
documented exemptions: NaN ``Q``, ``R`` in the runs of a batched 3-OM/EKF estimate that
are flagged in ``result.diverged`` together with a ``DivergenceWarning``, and an
indefinite CM estimate under ``constraint='none'`` with an ``IndefiniteEstimateWarning``.
Anything else is a failure: another exception type (at the innermost library frame),
a non-finite, asymmetric, non-PSD or wrongly shaped result, a RuntimeWarning, a
timeout, a CLI exit code other than 0/2 or a malformed CLI error line.

Environment variables:

``FUZZ_EXAMPLES=N``
    Examples per target (default about 150-250 each, derandomized: the same examples on
    every run of the project's default profile).
``FUZZ_SURVEY=1``
    Survey mode: never fail, record every failure and continue; not derandomized, so
    ``--hypothesis-seed=S`` picks the examples. At the end every distinct failure
    signature is written with its count and the shortest reproducer seen.
``FUZZ_REPORT=path.json``
    Where the JSON report goes (plus ``path.md``, a readable table); default
    ``$TMPDIR/filterpy_noisecov_fuzz_report.json`` in survey mode.
``FUZZ_REDUCE=0``
    In survey mode the smallest drawn reproducer of each signature is reduced further by
    source-level delta debugging (statements, keyword arguments, dict entries, CLI
    option pairs dropped, shapes cut) as long as it still shows the same signature; this
    turns that off.
``FUZZ_SHRINK=N``
    In survey mode, also look for a smaller reproducer of each signature with
    ``hypothesis.find`` (up to N examples each, slow: seconds per signature).
``FUZZ_TIMEOUT=seconds``
    Per-example time limit (default 60; an example running longer is a failure).

A summary table is printed at the end of a survey or of a run with ``FUZZ_EXAMPLES`` or
``FUZZ_REPORT`` set. Example::

    FUZZ_SURVEY=1 FUZZ_EXAMPLES=2000 FUZZ_REPORT=/tmp/fuzz1.json \\
        python -m pytest tests/test_fuzz.py -p no:cacheprovider --hypothesis-seed=1
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import random
import re
import shutil
import signal
import sys
import tempfile
import threading
import time
import traceback
import warnings
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, find, given, reject, settings
from hypothesis.errors import NoSuchExample

import filterpy_noisecov
from filterpy_noisecov.exceptions import NoiseCovError, NoiseCovWarning

from . import fuzz_strategies as fs

SURVEY = os.environ.get("FUZZ_SURVEY", "") not in ("", "0")
TIMEOUT = float(os.environ.get("FUZZ_TIMEOUT", "60"))
SHRINK = int(os.environ.get("FUZZ_SHRINK", "0") or 0)
REDUCE = os.environ.get("FUZZ_REDUCE", "1") not in ("", "0")
#: Default examples per target (the recursive estimators and tune are the slow ones).
DEFAULT_EXAMPLES = {"estimate-cm": 250, "estimate-recursive": 150, "tune": 150, "cli": 200}
#: Relative tolerances of the symmetry and PSD checks.
RTOL = 1e-9

LIB = os.path.dirname(os.path.abspath(filterpy_noisecov.__file__)) + os.sep
ROOT = os.path.dirname(LIB.rstrip(os.sep)) + os.sep
WARNINGS_FILE = os.path.abspath(warnings.__file__)
THIS_FILE = os.path.abspath(__file__)


# ---------------------------------------------------------------------------------------------
# Running one case
# ---------------------------------------------------------------------------------------------


class FuzzTimeout(BaseException):
    """Raised by the alarm: not an Exception, so library ``except Exception`` cannot eat it."""


@contextlib.contextmanager
def time_limit(seconds: float):
    if (
        seconds <= 0
        or not hasattr(signal, "SIGALRM")
        or threading.current_thread() is not threading.main_thread()
    ):
        yield
        return

    def on_alarm(signum: int, frame: Any) -> None:
        raise FuzzTimeout(f"example ran longer than {seconds:g} s")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def rel(path: str) -> str:
    """A short file name: relative to the project, or from the package name on in site-packages."""
    path = os.path.abspath(path) if not path.startswith("<") else path
    if path.startswith(ROOT):
        return path[len(ROOT) :]
    marker = os.sep + "site-packages" + os.sep
    if marker in path:
        return path.split(marker, 1)[1]
    return path


def normalise(message: str, limit: int = 90) -> str:
    """First line of a message with numbers replaced by ``#`` (so signatures group)."""
    lines = str(message).strip().splitlines()
    text = lines[0] if lines else ""
    text = re.sub(r"0x[0-9a-f]+", "#", text)
    text = re.sub(r"[-+]?\d+(\.\d*)?([eE][-+]?\d+)?", "#", text)
    text = re.sub(r"\s+", " ", text)
    return text[:limit] + ("..." if len(text) > limit else "")


def library_site(frames: list[tuple[str, int, str]]) -> str:
    """``file:line (function)`` of the innermost library frame (or the innermost frame)."""
    inside = [f for f in frames if f[0].startswith(LIB)]
    filename, lineno, name = inside[-1] if inside else frames[-1]
    return f"{rel(filename)}:{lineno} ({name})"


class WarningRecorder:
    """``warnings.showwarning`` replacement that also notes where (in the library) it fired."""

    def __init__(self) -> None:
        self.items: list[tuple[type[Warning], str, str, str]] = []

    def __call__(
        self,
        message: Warning | str,
        category: type[Warning],
        filename: str,
        lineno: int,
        file: Any = None,
        line: str | None = None,
    ) -> None:
        frames = []
        frame = sys._getframe(1)
        while frame is not None:
            name = frame.f_code.co_filename
            if name not in (WARNINGS_FILE, THIS_FILE):
                frames.append((name, frame.f_lineno, frame.f_code.co_name))
            frame = frame.f_back
        frames.reverse()
        site = library_site(frames) if frames else f"{rel(filename)}:{lineno}"
        origin = f"{rel(filename)}:{lineno}"
        self.items.append((category, str(message), site, origin))


@dataclass
class Outcome:
    """What one example did."""

    error: str | None = None  # documented error class (or "exit 2" for the CLI)
    message: str = ""  # its normalised message
    valid: bool = False
    rejected: str | None = None  # the harness could not set the example up
    warnings: list[str] = field(default_factory=list)  # NoiseCovWarning classes
    other_warnings: list[str] = field(default_factory=list)  # third-party, not failures
    failures: list[tuple[str, str, str]] = field(default_factory=list)  # (kind, sig, detail)
    seconds: float = 0.0

    def fail(self, kind: str, signature: str, detail: str = "") -> None:
        self.failures.append((kind, signature, detail))


def cleanup(ns: dict[str, Any]) -> None:
    d = ns.get("d")
    if isinstance(d, str) and d.startswith(tempfile.gettempdir()) and os.path.isdir(d):
        shutil.rmtree(d, ignore_errors=True)


def run_case(case: fs.Case) -> Outcome:
    """Set the case up (unchecked), run its library calls (checked) and classify."""
    ns: dict[str, Any] = {"__name__": "__fuzz__"}
    try:
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore")
            exec(compile(case.setup_source, "<fuzz-setup>", "exec"), ns)
    except Exception as exc:
        cleanup(ns)
        return Outcome(rejected=f"{type(exc).__name__}: {normalise(str(exc))}")
    recorder = WarningRecorder()
    stdout, stderr = io.StringIO(), io.StringIO()
    raised: BaseException | None = None
    start = time.perf_counter()
    try:
        with warnings.catch_warnings(record=True):
            warnings.simplefilter("always")
            warnings.showwarning = recorder  # restored by catch_warnings
            with (
                np.errstate(over="warn", divide="warn", invalid="warn", under="ignore"),
                contextlib.redirect_stdout(stdout),
                contextlib.redirect_stderr(stderr),
                time_limit(TIMEOUT),
            ):
                try:
                    exec(compile(case.call_source, "<fuzz-case>", "exec"), ns)
                except (Exception, SystemExit, FuzzTimeout) as exc:
                    raised = exc
        seconds = time.perf_counter() - start
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            outcome = classify(
                case, ns, raised, recorder.items, stdout.getvalue(), stderr.getvalue()
            )
        outcome.seconds = seconds
        return outcome
    finally:
        cleanup(ns)


# ---------------------------------------------------------------------------------------------
# Classification
# ---------------------------------------------------------------------------------------------


def classify(
    case: fs.Case,
    ns: dict[str, Any],
    raised: BaseException | None,
    warns: list[tuple[type[Warning], str, str, str]],
    stdout: str,
    stderr: str,
) -> Outcome:
    out = Outcome()
    for category, message, site, origin in warns:
        if issubclass(category, NoiseCovWarning):
            out.warnings.append(category.__name__)
        elif issubclass(category, RuntimeWarning) or origin.startswith(
            "filterpy_noisecov" + os.sep
        ):
            out.fail(
                "warning",
                f"{category.__name__} at {site}: {normalise(message)}",
                f"{category.__name__}: {message} (issued at {origin})",
            )
        else:
            out.other_warnings.append(f"{category.__name__} at {origin}")
    if raised is not None:
        frames = [
            (f.filename, f.lineno or 0, f.name) for f in traceback.extract_tb(raised.__traceback__)
        ]
        site = library_site(frames) if frames else "?"
        if isinstance(raised, FuzzTimeout):
            out.fail("timeout", f"timeout ({TIMEOUT:g} s) at {site}", str(raised))
        elif isinstance(raised, NoiseCovError):
            out.error = type(raised).__name__
            out.message = normalise(str(raised), 70)
        else:
            name = type(raised).__name__
            detail = "".join(traceback.format_exception_only(type(raised), raised)).strip()
            inner = f"{rel(frames[-1][0])}:{frames[-1][1]} ({frames[-1][2]})" if frames else "?"
            out.fail(
                "exception",
                f"{name} at {site}: {normalise(str(raised))}",
                f"{detail}\n  raised in {inner}",
            )
        return out
    if case.target == "cli":
        check_cli(case, ns, stdout, stderr, out)
    elif case.target == "tune":
        check_tuned(ns, out)
    else:
        check_estimate(ns, out)
    if not out.failures:
        out.valid = out.error is None
    return out


def check_matrices(
    out: Outcome,
    label: str,
    value: Any,
    size: int | None,
    context: str,
    *,
    skip_runs: np.ndarray | None = None,
    psd: bool = True,
) -> None:
    """Finite, square of ``size``, symmetric and PSD (per run of a batch)."""
    try:
        A = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        out.fail("wrong-type result", f"non-numeric result: {label} [{context}]", str(exc))
        return
    if A.size == 0 and size is None:
        return  # JSON writes a 0 x 0 matrix (or an empty batch) as []
    if (
        A.ndim not in (2, 3)
        or A.shape[-1] != A.shape[-2]
        or (size is not None and A.shape[-1] != size)
    ):
        out.fail(
            "wrong-shape result",
            f"wrong-shape result: {label} [{context}]",
            f"{label}.shape = {A.shape}, expected ({size}, {size}) or (n_runs, {size}, {size})",
        )
        return
    stack = A if A.ndim == 3 else A[None]
    keep = np.ones(stack.shape[0], dtype=bool)
    if skip_runs is not None and A.ndim == 3:
        keep &= ~np.asarray(skip_runs, dtype=bool).reshape(-1)[: stack.shape[0]]
    stack = stack[keep]
    if not np.all(np.isfinite(stack)):
        out.fail(
            "non-finite result",
            f"non-finite result: {label} [{context}]",
            f"{label} = {np.array2string(A, precision=4, threshold=20)}",
        )
        return
    for M in stack:
        scale = float(np.max(np.abs(M))) if M.size else 0.0
        if scale == 0.0:
            continue
        S = M / scale
        asym = float(np.max(np.abs(S - S.T)))
        if asym > RTOL:
            out.fail(
                "asymmetric result",
                f"asymmetric result: {label} [{context}]",
                f"max|{label} - {label}.T| / max|{label}| = {asym:.3g}",
            )
            return
        smallest = float(np.linalg.eigvalsh(0.5 * (S + S.T))[0])
        if psd and smallest < -RTOL:
            out.fail(
                "non-PSD result",
                f"non-PSD result: {label} [{context}]",
                f"smallest eigenvalue of {label} / max|{label}| = {smallest:.3g}; "
                f"{label} = {np.array2string(M, precision=4, threshold=20)}",
            )
            return


def estimate_context(result: Any) -> str:
    method = getattr(result, "method", "?")
    options = getattr(result, "options", {}) or {}
    extra = options.get("gain") or options.get("variant")
    return f"{method}, {extra}" if extra else str(method)


def check_estimate(ns: dict[str, Any], out: Outcome) -> None:
    result = ns.get("result")
    model = ns.get("model")
    if result is None or not hasattr(result, "Q") or not hasattr(result, "R"):
        out.fail("wrong-type result", f"result without Q and R: {type(result).__name__}")
        return
    g = getattr(model, "n_noise", None)
    p = getattr(model, "n_outputs", None)
    context = estimate_context(result)
    skip = None
    diverged = getattr(result, "diverged", None)
    if diverged is not None and np.any(diverged):
        if np.ndim(diverged) == 0:
            out.fail("non-finite result", f"single-log result flagged diverged [{context}]")
        elif "DivergenceWarning" not in out.warnings:
            out.fail("non-finite result", f"diverged runs without a DivergenceWarning [{context}]")
        skip = np.asarray(diverged)
    psd = not (
        getattr(result, "options", {}).get("constraint") == "none"
        and "IndefiniteEstimateWarning" in out.warnings
    )
    check_matrices(out, "Q", result.Q, g, context, skip_runs=skip, psd=psd)
    check_matrices(out, "R", result.R, p, context, skip_runs=skip, psd=psd)


def check_tuned(ns: dict[str, Any], out: Outcome) -> None:
    result = ns.get("result")
    kf = ns.get("kf")
    report = getattr(result, "estimate", None)
    tuned = getattr(result, "filter", None)
    if report is None or tuned is None:
        out.fail("wrong-type result", f"tune returned {type(result).__name__}")
        return
    n = int(getattr(kf, "dim_x", -1))
    p = int(getattr(kf, "dim_z", -1))
    context = "tune, " + estimate_context(getattr(report, "estimate", None))
    check_matrices(out, "Q", report.Q, n, context)
    check_matrices(out, "R", report.R, p, context)
    check_matrices(out, "filter.Q", tuned.Q, n, context)
    check_matrices(out, "filter.R", tuned.R, p, context)
    K = np.asarray(getattr(tuned, "K", np.zeros((n, p))), dtype=np.float64)
    if K.shape != (n, p) or not np.all(np.isfinite(K)):
        out.fail(
            "non-finite result",
            f"non-finite or wrong-shape filter.K [{context}]",
            f"K = {np.array2string(K, precision=4)}",
        )


def check_cli(case: fs.Case, ns: dict[str, Any], stdout: str, stderr: str, out: Outcome) -> None:
    rc = ns.get("rc")
    if rc == 2:
        lines = stderr.splitlines()
        if len(lines) != 1 or not lines[0].startswith("noisecov: "):
            first = lines[0] if lines else ""
            out.fail(
                "cli protocol",
                f"exit 2 without one 'noisecov: ' stderr line ({len(lines)} lines): "
                f"{normalise(first, 60)}",
                stderr[:2000],
            )
        out.error = "exit 2"
        out.message = normalise(stderr, 70)
        return
    if rc != 0:
        out.fail("cli protocol", f"exit code {rc!r}", stderr[:2000])
        return
    if "'--json', '-'" in case.call_source:
        text = stdout
    else:
        try:
            with open(os.path.join(ns["d"], "out.json"), encoding="utf-8") as handle:
                text = handle.read()
        except OSError as exc:
            out.fail("cli protocol", "exit 0 but --json FILE not written", str(exc))
            return
    try:
        payload = json.loads(text)
        Q, R = payload["Q"], payload["R"]
    except (ValueError, KeyError, TypeError) as exc:
        out.fail(
            "cli protocol", "exit 0 without a JSON result with Q and R", f"{exc}: {text[:300]}"
        )
        return
    context = f"cli, {payload.get('method', '?')}"
    skip = None
    diverged = payload.get("diverged") if isinstance(payload, dict) else None
    if isinstance(diverged, list) and any(diverged) and "DivergenceWarning" in out.warnings:
        skip = np.asarray(diverged, dtype=bool)  # documented: flagged runs of a batch are NaN
    check_matrices(out, "Q", nones_to_nan(Q), None, context, skip_runs=skip)
    check_matrices(out, "R", nones_to_nan(R), None, context, skip_runs=skip)


def nones_to_nan(value: Any) -> Any:
    if isinstance(value, list):
        return [nones_to_nan(v) for v in value]
    return np.nan if value is None else value


# ---------------------------------------------------------------------------------------------
# Counters and the report
# ---------------------------------------------------------------------------------------------


def new_stats() -> dict[str, Any]:
    return {
        "examples": 0,
        "rejected": 0,
        "valid_returns": 0,
        "documented_errors": 0,
        "failed_examples": 0,
        "seconds": 0.0,
        "errors_by_class": Counter(),
        "warnings_by_class": Counter(),
        "other_warnings": Counter(),
        "failures_by_kind": Counter(),
        "rejected_by_reason": Counter(),
        "errors_by_message": Counter(),
    }


STATS: dict[str, dict[str, Any]] = {target: new_stats() for target in fs.STRATEGIES}
SIGNATURES: dict[str, dict[str, dict[str, Any]]] = {target: {} for target in fs.STRATEGIES}


def record(case: fs.Case, outcome: Outcome) -> None:
    stats = STATS[case.target]
    stats["examples"] += 1
    stats["seconds"] += outcome.seconds
    if outcome.rejected:
        stats["rejected"] += 1
        stats["rejected_by_reason"][outcome.rejected[:80]] += 1
        return
    stats["warnings_by_class"].update(outcome.warnings)
    stats["other_warnings"].update(outcome.other_warnings)
    if outcome.error:
        stats["documented_errors"] += 1
        stats["errors_by_class"][outcome.error] += 1
        stats["errors_by_message"][f"{outcome.error}: {outcome.message}"] += 1
    if outcome.valid:
        stats["valid_returns"] += 1
    if not outcome.failures:
        return
    stats["failed_examples"] += 1
    source = case.source()
    if outcome.error:
        status = "documented error"
    elif any(kind in ("exception", "timeout") for kind, _, _ in outcome.failures):
        status = "other exception"
    else:
        status = "returned"
    for kind, signature, detail in dict.fromkeys(outcome.failures):
        stats["failures_by_kind"][kind] += 1
        entry = SIGNATURES[case.target].get(signature)
        if entry is None:
            entry = SIGNATURES[case.target][signature] = {"kind": kind, "count": 0, "outcomes": {}}
        entry["count"] += 1
        entry["outcomes"][status] = entry["outcomes"].get(status, 0) + 1
        if "case" not in entry or fs.case_size(case) < fs.case_size(entry["case"]):
            entry.update(case=case, reproducer=source, detail=detail)


def explain(case: fs.Case, outcome: Outcome) -> str:
    lines = [f"{case.target}: {len(outcome.failures)} contract violation(s):"]
    for kind, signature, detail in outcome.failures:
        lines.append(f"  [{kind}] {signature}")
        if detail:
            lines.extend("      " + d for d in detail.splitlines()[:6])
    lines += ["reproducer:", case.source()]
    return "\n".join(lines)


def has_signature(signature: str) -> Any:
    """Predicate: the case shows ``signature`` and breaks in no way of its own (a reduced
    snippet must not, e.g., end in a NameError after a needed line was dropped)."""

    def hits(case: fs.Case) -> bool:
        found = {sig for _, sig, _ in run_case(case).failures}
        return signature in found and not any(" at <fuzz" in sig for sig in found - {signature})

    return hits


def reduce_signatures() -> None:
    """Make each signature's reproducer smaller: source-level delta debugging of the smallest
    drawn one, and (``FUZZ_SHRINK=N``) a ``hypothesis.find`` search, keeping the smaller."""
    for target, signatures in SIGNATURES.items():
        for signature, entry in signatures.items():
            hits = has_signature(signature)
            candidates = [entry["case"]]
            if SHRINK:
                found = shrink_signature(target, signature, SHRINK)
                if found is not None:
                    candidates.append(found)
            best = min((fs.reduce_case(c, hits) for c in candidates), key=fs.case_size)
            if fs.case_size(best) < fs.case_size(entry["case"]) and hits(best):
                entry.update(case=best, reproducer=best.source(), reduced=True)


def shrink_signature(target: str, signature: str, budget: int) -> fs.Case | None:
    """A small reproducer of ``signature`` found (and shrunk) by ``hypothesis.find``."""
    hits = has_signature(signature)
    try:
        found = find(
            fs.STRATEGIES[target](),
            hits,
            settings=settings(
                max_examples=budget,
                database=None,
                deadline=None,
                suppress_health_check=list(HealthCheck),
                phases=[Phase.generate, Phase.shrink],
            ),
            random=random.Random(len(signature)),
        )
    except (NoSuchExample, Exception):
        return None
    return found


def build_report(config: Any) -> dict[str, Any]:
    seed = None
    with contextlib.suppress(ValueError, AttributeError):
        seed = config.getoption("hypothesis_seed")
    targets: dict[str, Any] = {}
    for target, stats in STATS.items():
        if not stats["examples"]:
            continue
        plain = {k: (dict(v) if isinstance(v, Counter) else v) for k, v in stats.items()}
        signatures = {
            sig: {k: v for k, v in entry.items() if k != "case"}
            for sig, entry in SIGNATURES[target].items()
        }
        targets[target] = {"stats": plain, "signatures": signatures}
    return {
        "runs": [
            {
                "seed": seed,
                "survey": SURVEY,
                "examples": {t: s["examples"] for t, s in STATS.items()},
            }
        ],
        "targets": targets,
    }


@pytest.fixture(scope="module", autouse=True)
def fuzz_summary(request: pytest.FixtureRequest):
    """Print (and write) the counters after a survey or a large run."""
    yield
    wanted = SURVEY or "FUZZ_EXAMPLES" in os.environ or "FUZZ_REPORT" in os.environ
    if not wanted or not any(s["examples"] for s in STATS.values()):
        return
    if SURVEY and REDUCE:
        reduce_signatures()
    report = build_report(request.config)
    path = os.environ.get("FUZZ_REPORT") or (
        os.path.join(tempfile.gettempdir(), "filterpy_noisecov_fuzz_report.json") if SURVEY else ""
    )
    if path:
        with open(path, "w", encoding="utf-8") as handle:
            json.dump(report, handle, indent=2)
        with open(os.path.splitext(path)[0] + ".md", "w", encoding="utf-8") as handle:
            handle.write(fs.format_markdown(report))
    capture = request.config.pluginmanager.getplugin("capturemanager")
    with capture.global_and_fixture_disabled() if capture else contextlib.nullcontext():
        print("\n" + fs.format_table(report) + (f"\nreport written to {path}" if path else ""))


# ---------------------------------------------------------------------------------------------
# The tests
# ---------------------------------------------------------------------------------------------


def fuzz_settings(target: str) -> settings:
    examples = int(os.environ.get("FUZZ_EXAMPLES") or DEFAULT_EXAMPLES[target])
    return settings(
        max_examples=examples,
        deadline=None,
        derandomize=not SURVEY,
        database=None,
        suppress_health_check=list(HealthCheck),
        print_blob=False,
        phases=(Phase.explicit, Phase.reuse, Phase.generate, Phase.target, Phase.shrink),
    )


def check(case: fs.Case) -> None:
    outcome = run_case(case)
    record(case, outcome)
    if outcome.rejected:
        reject()
    if outcome.failures and not SURVEY:
        raise AssertionError(explain(case, outcome))


@fuzz_settings("estimate-cm")
@given(case=fs.cm_cases())
def test_fuzz_estimate_cm(case: fs.Case) -> None:
    check(case)


@fuzz_settings("estimate-recursive")
@given(case=fs.recursive_cases())
def test_fuzz_estimate_threeom_ekf(case: fs.Case) -> None:
    check(case)


@fuzz_settings("tune")
@given(case=fs.tune_cases())
def test_fuzz_tune(case: fs.Case) -> None:
    check(case)


@fuzz_settings("cli")
@given(case=fs.cli_cases())
def test_fuzz_cli(case: fs.Case) -> None:
    check(case)
