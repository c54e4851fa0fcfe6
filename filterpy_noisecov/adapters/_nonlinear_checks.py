"""The innovation checks of a tuned nonlinear filter: whiteness and NIS of its standardised
innovations ``chol(S_k)^-1 y_k`` (white with unit covariance when ``Q`` and ``R`` are right)."""

from __future__ import annotations

import numpy as np
import scipy.stats

from .._linalg import FloatArray
from .._nonlinear_pass import ObservedSteps, PassOutput
from .._tuning import TEST_LEVEL
from ..diagnostics import WhitenessReport, whiteness
from ..exceptions import NoiseCovError

__all__ = ["diagnose", "failed_tests", "standardised"]


def standardised(out: PassOutput, steps: ObservedSteps, run: int = 0) -> FloatArray:
    """``chol(S_k)^-1 y_k`` over each step's observed entries (NaN where missing)."""
    e = out.innovations[run]
    S = out.covariances[run]
    eps = np.full(e.shape, np.nan)
    for o, rows in steps.groups:
        L = np.linalg.cholesky(S[rows][:, o[:, None], o[None, :]])
        eps[rows[:, None], o[None, :]] = np.linalg.solve(L, e[rows][:, o][:, :, None])[:, :, 0]
    return eps


def diagnose(out: PassOutput, steps: ObservedSteps) -> WhitenessReport | None:
    if not np.isfinite(out.log_likelihood[0]):
        return None
    try:
        return whiteness(standardised(out, steps), np.eye(out.innovations.shape[-1]))
    except (NoiseCovError, np.linalg.LinAlgError):
        return None


def failed_tests(report: WhitenessReport) -> str:
    p = report.autocorrelation.shape[-1]
    values = report.n_observed_values
    lo = p * scipy.stats.chi2.ppf(TEST_LEVEL / 2, values) / values
    hi = p * scipy.stats.chi2.isf(TEST_LEVEL / 2, values) / values
    problems = []
    if report.p_value < TEST_LEVEL:
        problems.append(f"not white (portmanteau p-value {report.p_value:.2g})")
    if report.nis_mean is not None and not lo <= report.nis_mean <= hi:
        problems.append(
            f"inconsistent (mean NIS {report.nis_mean:.3g}, expected {lo:.3g}..{hi:.3g})"
        )
    return " and ".join(problems)
