"""Result records of nonlinear tuning: the estimate and the tuning report."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from ._linalg import FloatArray
from ._result import (
    IdentifiabilityReport,
    MLEEstimate,
    fields_dict,
    freeze_arrays,
    indented_matrix,
)
from .diagnostics import WhitenessReport, plot_autocorrelation

__all__ = ["NonlinearMLEEstimate", "NonlinearTuningReport"]


@dataclass(frozen=True, eq=False)
class NonlinearMLEEstimate(MLEEstimate):
    """Maximum likelihood of a nonlinear filter's innovations (:func:`estimate_nonlinear`).

    The fields of :class:`MLEEstimate` (``Q`` in the coordinates of ``noise_input``,
    standard errors from the observed information, log-likelihood, AIC, BIC) and:

    Attributes
    ----------
    filter_kind : {"ukf", "ekf"}
    vectorized : bool
        True when the passes ran vectorised (the functions called on batches).
    n_passes : int
        Passes over the log: a vectorised pass of many parameter sets counts once,
        a plain pass once per parameter set (``n_evaluations`` counts the sets).
    start : str or tuple of str
        Where the search started (``"filter"``: the filter's own ``Q``, ``R``;
        ``"cm"``: the correlation method on the filter's linearisation), per run.
    start_log_likelihood : float or (n_runs,) ndarray
        The log-likelihood there.
    start_candidates : tuple of (str, float or ndarray)
        Every start that was evaluated and its log-likelihood (``nan``: it failed; see
        ``notes``).
    identifiability : IdentifiabilityReport or tuple of IdentifiabilityReport
        The rank test of the curvature at the estimate (per run for a batch): its
        null space holds the directions (in the entries) along which the likelihood
        is flat.
    noise_input : (n, g) ndarray
        ``G``: the filter's ``Q`` is ``G Q G^T`` (identity unless ``q_structure`` is
        ``"scale"`` or ``"factor"``).
    """

    filter_kind: str = "ukf"
    vectorized: bool = False
    n_passes: int = 0
    start: Any = "filter"
    start_log_likelihood: Any = float("nan")
    start_candidates: tuple[tuple[str, Any], ...] = ()
    identifiability: Any = None
    noise_input: FloatArray | None = None

    _array_fields: ClassVar[tuple[str, ...]] = ("noise_input",)

    def _extra_lines(self) -> list[str]:
        lines = super()._extra_lines()
        kind = "vectorised" if self.vectorized else "plain (the filter's own predict/update)"
        lines.append(
            f"  {self.filter_kind.upper()}, {kind} passes: {self.n_passes} pass(es), "
            f"{self.n_evaluations} parameter set(s) evaluated"
        )
        starts = ", ".join(
            f"{label} {float(np.mean(value)):.6g}" for label, value in self.start_candidates
        )
        lines.append(f"  start: {self.start} (log-likelihood of the starts: {starts})")
        reports = (
            self.identifiability
            if isinstance(self.identifiability, tuple)
            else (self.identifiability,)
        )
        flat = [r for r in reports if isinstance(r, IdentifiabilityReport) and not r.identifiable]
        if flat:
            lines.append(f"  WARNING: the likelihood is flat in {len(flat)} run(s)")
        return lines


@dataclass(frozen=True, eq=False)
class NonlinearTuningReport:
    """What tuning a UKF or EKF found, and the innovation checks before and after.

    Arrays are read-only.

    Attributes
    ----------
    Q : (n, n) ndarray
        The tuned ``Q`` in the filter's coordinates (``G Q G^T`` of the estimate).
    R : (p, p) ndarray
    estimate : NonlinearMLEEstimate
        The estimate itself (entries, standard errors, passes, start).
    standard_errors : (k,) ndarray
        Of ``estimate.entries`` (``estimate.entry_names``).
    q_scale : float or None
        With ``q_structure="scale"``: the factor applied to the filter's ``Q``.
    iterations : int
        Scoring iterations.
    converged : bool
    n_passes : int
        Filter passes the whole tuning took (start, search, curvature).
    before, after : WhitenessReport or None
        Whiteness and NIS of the standardised innovations
        ``chol(S_k)^-1 y_k`` of the filter with its original and its tuned ``Q``,
        ``R`` on the log (white with unit covariance when they are right).
    """

    Q: FloatArray
    R: FloatArray
    estimate: NonlinearMLEEstimate
    standard_errors: FloatArray
    q_scale: float | None
    iterations: int
    converged: bool
    n_passes: int
    before: WhitenessReport | None
    after: WhitenessReport | None

    def __post_init__(self) -> None:
        for name in ("Q", "R", "standard_errors"):
            object.__setattr__(self, name, freeze_arrays(getattr(self, name)))

    def summary(self) -> str:
        """Readable report: estimate, passes, standard errors, before/after diagnostics."""
        est = self.estimate
        lines = [
            f"Nonlinear tuning ({est.filter_kind.upper()}): {self.iterations} scoring "
            f"iteration(s), {self.n_passes} filter pass(es), "
            f"{'converged' if self.converged else 'NOT converged'}",
            "  Q =\n" + indented_matrix(self.Q),
            "  R =\n" + indented_matrix(self.R),
        ]
        if self.q_scale is not None:
            lines.append(f"  Q = {self.q_scale:.6g} x the original Q")
        lines.append("  estimate (standard error):")
        entries = np.atleast_1d(np.asarray(est.entries))
        lines += [
            f"    {n:>16s} = {t:.6g} ({s:.3g})"
            for n, t, s in zip(est.entry_names, entries, self.standard_errors, strict=True)
        ]
        lines.append(
            f"  start: {est.start}, log-likelihood {float(est.start_log_likelihood):.6g} -> "
            f"{float(est.log_likelihood):.6g}"
        )
        lines += [f"  note: {note}" for note in est.notes]
        for label, report in (("before", self.before), ("after", self.after)):
            lines.append(f"  {label}: " + (report.summary() if report else "not available"))
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dictionary."""
        return fields_dict(self)

    def plot_autocorrelation(self, path: str | None = None) -> Any:
        """Figure of the standardised innovations' autocorrelation before and after."""
        reports = {k: v for k, v in (("before", self.before), ("after", self.after)) if v}
        return plot_autocorrelation(reports, path)
