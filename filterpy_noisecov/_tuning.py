"""From an estimate to a filter: the usable covariances, their gains, and the before/after checks.

This is what every tuning interface (filterpy, python-control, the command
line) shares: the estimate is turned into a usable filter by the documented
rules of :mod:`filterpy_noisecov._gain` (R floor, stability margin), the
innovations of the original and the tuned filter are tested for whiteness and
consistency (NIS) on the same data, and anything the caller should not miss
becomes a :class:`~filterpy_noisecov.TuningWarning` with the figures.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import scipy.stats

from ._arguments import closed_loop_matrix
from ._autocovariance import AutocovarianceMap
from ._filters import SchurFilter
from ._gain import SteadyStateGain, UsableFilter, burn_in_for, usable_filter
from ._innovations import filtered_innovations
from ._linalg import FloatArray
from ._model import LinearModel
from ._result import NoiseCovEstimate, fields_dict, freeze_arrays, indented_matrix
from ._uncertainty import WEAK_K_SIGMA, weak_directions
from ._warnings import warn
from .diagnostics import WhitenessReport, plot_autocorrelation, whiteness
from .exceptions import DimensionError, NoiseCovError, TuningWarning

__all__ = ["TEST_LEVEL", "TuningReport", "diagnose", "standardised_innovations", "tuning_report"]

#: A tuned filter whose innovations fail a test at this level gets a TuningWarning.
TEST_LEVEL = 1e-3


@dataclass(frozen=True, eq=False)
class TuningReport:
    """What tuning found: the new Q and R, how they were obtained, and the diagnostics.

    Arrays are read-only.

    Attributes
    ----------
    Q : (g, g) ndarray
        Tuned process-noise covariance in the caller's coordinates (the
        filter's own ``Q`` for filterpy; disturbance coordinates for
        python-control), including any lift (see ``adjustments``).
    R : (p, p) ndarray
        Tuned measurement-noise covariance (positive definite; floored).
    filter_gain, predictor_gain : ndarray
        Steady-state gains of the tuned covariances (filterpy's ``K`` is the
        filter gain; ``control.dlqe`` returns the predictor gain).
    prior_covariance : (n, n) ndarray
        Steady-state prior covariance ``P`` of the tuned filter.
    estimate : NoiseCovEstimate
        The estimate itself (Q, R in the estimator's coordinates, with its
        standard errors, boundary flags and passes).
    iterations : int
        Estimation passes (re-estimation with the gain of the previous estimate).
    converged : bool
        True when the last pass changed no parameter by more than the
        tolerance times its standard error (one-pass estimators: True unless
        they diverged).
    standard_errors : (k,) ndarray
        Standard errors of the estimated entries (``estimate.entry_names``).
    before, after : WhitenessReport or None
        Innovation diagnostics of the original and the tuned steady-state filter
        on the same data (None without a stabilising gain or without the
        measurements).
    q_scale : float or None
        With ``q_structure="scale"``: the factor applied to the original ``Q``.
    adjustments : tuple of str
        What was changed to make the filter usable (R floor, Q lift), each
        with its figures; empty when the estimate was used as it is.
    time_constant : float
        Time constant of the tuned filter's error dynamics, in samples.
    model_Q : ndarray
        The tuned ``Q`` in the estimator's model coordinates (the noise input
        ``G`` of the model; for a continuous system the sampled covariance).
    """

    Q: FloatArray
    R: FloatArray
    filter_gain: FloatArray
    predictor_gain: FloatArray
    prior_covariance: FloatArray
    estimate: NoiseCovEstimate
    iterations: int
    converged: bool
    standard_errors: FloatArray
    before: WhitenessReport | None
    after: WhitenessReport | None
    q_scale: float | None
    adjustments: tuple[str, ...] = ()
    time_constant: float = float("nan")
    model_Q: FloatArray | None = None

    def __post_init__(self) -> None:
        for name in ("Q", "R", "filter_gain", "predictor_gain", "prior_covariance", "model_Q"):
            object.__setattr__(self, name, freeze_arrays(getattr(self, name)))
        object.__setattr__(self, "standard_errors", freeze_arrays(self.standard_errors))

    def summary(self) -> str:
        """Readable report: estimate, passes, standard errors, before/after diagnostics."""
        lines = [
            f"Tuning: {self.iterations} estimation pass(es), "
            f"{'converged' if self.converged else 'NOT converged'}",
            "  Q =\n" + indented_matrix(self.Q),
            "  R =\n" + indented_matrix(self.R),
        ]
        if self.q_scale is not None:
            lines.append(f"  Q = {self.q_scale:.6g} x the original Q")
        est = self.estimate
        entries = np.atleast_1d(np.asarray(est.entries))
        if len(self.standard_errors) == len(est.entry_names):
            lines.append("  estimate (standard error):")
            lines += [
                f"    {n:>16s} = {t:.6g} ({s:.3g})"
                for n, t, s in zip(est.entry_names, entries, self.standard_errors, strict=True)
            ]
        ident = getattr(est, "identifiability", None)
        if ident is not None:
            lines.append(
                f"  identifiability: rank {ident.rank}/{ident.n_parameters}, "
                f"condition number {ident.condition_number:.3g}"
            )
        lines += est._boundary_lines()
        lines += [f"  adjusted: {line}" for line in self.adjustments]
        lines.append(f"  tuned filter time constant: {self.time_constant:.3g} samples")
        for label, report in (("before", self.before), ("after", self.after)):
            lines.append(f"  {label}: " + (report.summary() if report else "no stabilising gain"))
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dictionary."""
        return fields_dict(self)

    def plot_autocorrelation(self, path: str | None = None) -> Any:
        """Figure of the innovation autocorrelation before and after tuning."""
        reports = {k: v for k, v in (("before", self.before), ("after", self.after)) if v}
        return plot_autocorrelation(reports, path)


def diagnose(
    model: LinearModel,
    z: FloatArray,
    gain: SteadyStateGain,
    *,
    inputs: FloatArray | None,
    x0: FloatArray | None,
    noise: tuple[FloatArray, FloatArray] | None = None,
) -> WhitenessReport:
    """Whiteness and NIS of the filter of ``gain`` on the data.

    Without missing measurements: the steady-state filter's innovations and its ``S``.
    With missing ones (NaN) a fixed gain running open loop through a gap has
    innovations whose covariance after the gap is not ``S``, so the exact Kalman filter
    of the same ``Q``, ``R`` is run instead (see :func:`standardised_innovations`) and
    its standardised innovations, white with unit covariance when ``Q``, ``R`` are right,
    are tested (NIS: their mean square per observed scalar, times ``p``). ``noise`` is
    ``(Q, R)`` in model coordinates (default: recovered from ``gain``, whose DARE they
    solve); the burn-in is that of the steady-state filter in both cases.
    """
    u = np.zeros((*z.shape[:-1], model.n_inputs)) if inputs is None else inputs
    start = np.zeros(model.n_states) if x0 is None else x0
    burn = burn_in_for(closed_loop_matrix(model, gain.filter_gain), z.shape[-2])
    if np.isnan(z).any():
        eps = standardised_innovations(model, z, gain, u, start, noise)
        return whiteness(eps, np.eye(model.n_outputs), burn_in=burn)
    e = filtered_innovations(model, z, gain.filter_gain, u, start)
    return whiteness(e, gain.innovation_covariance, burn_in=burn)


#: The exact filter of :func:`standardised_innovations` is taken as steady once its prior
#: covariance is within this fraction of the steady-state one (largest entry).
STEADY_RTOL = 1e-10


def standardised_innovations(
    model: LinearModel,
    z: FloatArray,
    gain: SteadyStateGain,
    u: FloatArray,
    x0: FloatArray,
    noise: tuple[FloatArray, FloatArray] | None = None,
) -> FloatArray:
    """Standardised innovations of the exact Kalman filter of ``(Q, R)`` on a log with gaps.

    The filter starts from ``x0`` with the steady-state prior covariance of ``gain``,
    predicts only through a missing step, and updates with the observed entries ``o``
    of a partly observed one (their rows of ``H`` and ``R``). Each observed innovation
    vector is whitened by the Cholesky factor of its own ``S_oo = H_o P H_o^T + R_oo``:
    ``eps_o = chol(S_oo)^-1 e_o``, independent ``N(0, 1)`` scalars when ``(Q, R)`` are
    the truth. NaN where the measurement is missing.

    Where the prior covariance has returned to the steady state (to
    :data:`STEADY_RTOL`) and no measurement is missing, the filter is the
    steady-state one: that stretch runs through the fixed-gain kernel in one call,
    so only the steps around gaps cost a step of Python.
    """
    if z.ndim != 2:
        raise DimensionError(
            f"the diagnostics of a log with missing measurements take one log (N, p), got "
            f"shape {z.shape}."
        )
    F, H = model.F, model.H
    P_bar = gain.prior_covariance
    if noise is None:  # the DARE P = F P_post F^T + G Q G^T, S = H P H^T + R, solved back
        Qx = P_bar - F @ gain.posterior_covariance @ F.T
        R = gain.innovation_covariance - H @ P_bar @ H.T
    else:
        Qx = model.G @ noise[0] @ model.G.T
        R = np.asarray(noise[1], dtype=np.float64)
    Qx, R = 0.5 * (Qx + Qx.T), 0.5 * (R + R.T)
    n_steps = z.shape[0]
    observed = ~np.isnan(z)
    gaps = np.flatnonzero(~observed.all(axis=1))
    next_gap = np.append(gaps, n_steps)[np.searchsorted(gaps, np.arange(n_steps))]
    kernel = SchurFilter(model, gain.filter_gain)
    root_bar = np.linalg.cholesky(gain.innovation_covariance)
    eps = np.full(z.shape, np.nan)
    x, P = np.array(x0, dtype=np.float64), np.array(P_bar, dtype=np.float64)
    size = float(np.abs(P_bar).max(initial=0.0))
    steady, k = True, 0
    B, D, eye = model.B, model.D, np.eye(model.n_states)
    while k < n_steps:
        if steady and k < next_gap[k]:  # a gap-free stretch from the steady state
            stop = int(next_gap[k])
            e, x = kernel.run(z[k:stop], u[k:stop], x)
            eps[k:stop] = np.linalg.solve(root_bar, e.T).T
            k = stop
            continue
        seen = observed[k]
        if seen.any():
            H_o = H[seen]
            e_o = z[k, seen] - H_o @ x - D[seen] @ u[k]
            PHt = P @ H_o.T
            R_oo = R[np.ix_(seen, seen)]
            S = H_o @ PHt + R_oo
            root = np.linalg.cholesky(0.5 * (S + S.T))
            eps[k, seen] = np.linalg.solve(root, e_o)
            K = np.linalg.solve(S, PHt.T).T
            x = x + K @ e_o
            IKH = eye - K @ H_o
            P = IKH @ P @ IKH.T + K @ R_oo @ K.T  # Joseph form: stays PSD
        x = F @ x + B @ u[k]
        P = F @ P @ F.T + Qx
        P = 0.5 * (P + P.T)
        steady = float(np.abs(P - P_bar).max(initial=0.0)) <= STEADY_RTOL * size
        k += 1
    return eps


def _nis_upper(report: WhitenessReport) -> float:
    """Upper TEST_LEVEL limit of the mean NIS of a correct filter (chi-square)."""
    if report.has_gaps:  # p times the mean over the observed scalars
        p, values = report.autocorrelation.shape[-1], report.n_observed_values
        return float(p * scipy.stats.chi2.isf(TEST_LEVEL / 2, values) / values)
    dof = report.n_samples * report.autocorrelation.shape[-1]
    return float(scipy.stats.chi2.isf(TEST_LEVEL / 2, dof) / report.n_samples)


class Expected(NamedTuple):
    """What the innovation tests of a filter should show if the truth is the estimate
    up to its standard errors (the null hypothesis of the tuning checks)."""

    portmanteau_mean: float
    portmanteau_sd: float
    nis_mean: float
    nis_sd: float

    def limits(self) -> tuple[float, float, float]:
        """Upper limit of the portmanteau statistic and the NIS interval, at TEST_LEVEL."""
        z1 = float(scipy.stats.norm.isf(TEST_LEVEL))
        z2 = float(scipy.stats.norm.isf(TEST_LEVEL / 2))
        return (
            self.portmanteau_mean + z1 * self.portmanteau_sd,
            self.nis_mean - z2 * self.nis_sd,
            self.nis_mean + z2 * self.nis_sd,
        )


def expected_tests(
    model: LinearModel,
    gain: SteadyStateGain,
    estimate: NoiseCovEstimate,
    n_samples: float,
    n_lags: int,
    nis_samples: float | None = None,
) -> Expected:
    """Mean and spread of the portmanteau statistic and the mean NIS of ``gain``'s
    innovations when the true ``(Q, R)`` is ``estimate`` plus an error with the
    estimate's own covariance.

    The innovations of a fixed gain have autocovariances linear in ``(Q, R)``
    (``C_j = C_j(estimate) + sum_i delta_i A_ij``), so with ``delta ~ N(0, Sigma)``
    the statistic ``N sum_j tr(C_j^T S^-1 C_j S^-1)`` has mean
    ``dof + N (b^T M b + tr(M Sigma))`` (``b`` the lags of the estimate itself,
    nonzero when the filter was floored) and the mean NIS ``tr(S^-1 C_0) / p``
    ... a mean and a spread from the same linear map. Without a usable covariance
    (NaN) the plain white-noise values are returned. With gaps ``n_samples`` is the
    mean number of pairs per lag and ``nis_samples`` the observed values over ``p``
    (the tested filter is then the exact one, to which the steady-state map is the
    approximation of its gap-free stretches).
    """
    p = model.n_outputs
    S_inv = np.linalg.inv(gain.innovation_covariance)
    dof = p * p * n_lags
    sigma = np.asarray(estimate.parameter_covariance)
    structure = estimate.structure
    mapping = AutocovarianceMap(model, gain.filter_gain, n_lags + 1)
    C_q, C_r = mapping(structure.Q.basis, structure.R.basis)
    basis = np.concatenate([C_q, C_r])  # (k, lags + 1, p, p): d C_j / d theta_i
    C_q0, C_r0 = mapping(np.asarray(estimate.Q)[None], np.asarray(estimate.R)[None])
    centre = C_q0[0] + C_r0[0]  # the lags if the estimate were the truth
    W = np.einsum("ab,jbc->jac", S_inv, centre[1:])  # S^-1 C_j
    bias = n_samples * float(np.einsum("jab,jba->", W, W))
    nis_mean = float(np.trace(S_inv @ centre[0]))
    n_nis = n_samples if nis_samples is None else nis_samples
    if not np.all(np.isfinite(sigma)):
        return Expected(dof + bias, np.sqrt(2.0 * dof), nis_mean, np.sqrt(2.0 * p / n_nis))
    V = np.einsum("ab,ijbc->ijac", S_inv, basis[:, 1:])  # S^-1 A_ij
    M = n_samples * np.einsum("ijab,ljba->il", V, V)
    MS = M @ sigma
    mean = dof + bias + float(np.trace(MS))
    var = 2.0 * dof + 2.0 * float(np.trace(MS @ MS))
    g = np.einsum("ab,iba->i", S_inv, basis[:, 0])
    nis_var = 2.0 * p / n_nis + float(g @ sigma @ g)
    return Expected(mean, float(np.sqrt(var)), nis_mean, float(np.sqrt(nis_var)))


def _failed_tests(report: WhitenessReport, expected: Expected) -> str:
    """The innovation tests the tuned filter fails at TEST_LEVEL, with the figures ('' if none)."""
    problems = []
    limit, lo, hi = expected.limits()
    if report.portmanteau > limit:
        problems.append(
            f"not white (portmanteau {report.portmanteau:.1f} on {report.dof} dof, above "
            f"{limit:.1f}, the {1 - TEST_LEVEL:.1%} limit with the estimate's standard errors)"
        )
    if report.nis_mean is not None and not lo <= report.nis_mean <= hi:
        problems.append(
            f"inconsistent (mean NIS {report.nis_mean:.3g}, expected {lo:.3g} .. {hi:.3g})"
        )
    return " and ".join(problems)


def tuning_report(
    model: LinearModel,
    z: FloatArray | None,
    estimate: NoiseCovEstimate,
    start: tuple[FloatArray, FloatArray],
    *,
    to_caller: Callable[[FloatArray], FloatArray],
    inputs: FloatArray | None,
    x0: FloatArray | None,
    n_samples: int,
    q_scale: float | None = None,
) -> TuningReport:
    """The usable filter of ``estimate``, its gains and the before/after diagnostics on ``z``.

    ``start`` holds the covariances the caller started from (model
    coordinates); ``to_caller`` maps a model-coordinate ``Q`` to the caller's
    (e.g. ``G Q G^T`` for a filterpy filter). ``z`` None skips the diagnostics
    (only innovations were logged).
    """
    k_q = len([n for n in estimate.entry_names if n.startswith("Q")])
    se = np.asarray(estimate.standard_errors)
    scale = float(np.nanmax(se[:k_q], initial=0.0)) if k_q else 0.0

    weak = weak_directions(
        estimate.structure, np.asarray(estimate.Q), np.asarray(estimate.parameter_covariance)
    )

    def consistent(gain: SteadyStateGain) -> bool:
        """The filter is not overconfident on the log: its mean NIS is below the upper
        TEST_LEVEL limit of a correct filter (not widened by the estimate's uncertainty,
        which is large exactly where a filter is fragile)."""
        report = diagnose(model, z, gain, inputs=inputs, x0=x0)  # type: ignore[arg-type]
        return report.nis_mean is None or report.nis_mean <= _nis_upper(report)

    usable = usable_filter(
        model,
        estimate.Q,
        estimate.R,
        n_samples=n_samples,
        q_scale=scale,
        consistent=None if z is None else consistent,
        directions=weak[0],
    )
    adjustments = tuple(usable.describe())
    before = after = None
    if z is not None:
        try:
            old = usable_filter(model, start[0], start[1], n_samples=n_samples)
            before = diagnose(model, z, old.gain, inputs=inputs, x0=x0, noise=(old.Q, old.R))
        except NoiseCovError:
            before = None
        after = diagnose(model, z, usable.gain, inputs=inputs, x0=x0, noise=(usable.Q, usable.R))
    expected = None if after is None else _expected_after(model, usable, estimate, after)
    _warn(usable, float(np.max(weak[1], initial=0.0)), after, expected)
    converged = getattr(estimate, "refinement_converged", None)
    diverged = np.any(getattr(estimate, "diverged", False))
    return TuningReport(
        Q=to_caller(usable.Q),
        R=usable.R,
        filter_gain=usable.gain.filter_gain,
        predictor_gain=usable.gain.predictor_gain,
        prior_covariance=usable.gain.prior_covariance,
        estimate=estimate,
        iterations=int(getattr(estimate, "passes", 1)),
        converged=bool(converged) if converged is not None else not diverged,
        standard_errors=se,
        before=before,
        after=after,
        q_scale=q_scale,
        adjustments=adjustments,
        time_constant=usable.time_constant,
        model_Q=usable.Q,
    )


def _expected_after(
    model: LinearModel, usable: UsableFilter, estimate: NoiseCovEstimate, after: WhitenessReport
) -> Expected:
    """:func:`expected_tests` for the tuned filter's report (with gaps: its counts)."""
    lags = after.autocorrelation.shape[0]
    if not after.has_gaps:
        return expected_tests(model, usable.gain, estimate, after.n_samples, lags)
    pairs = float(np.mean(after.pair_counts[1:]))
    nis = after.n_observed_values / model.n_outputs
    return expected_tests(model, usable.gain, estimate, pairs, lags, nis)


def _warn(
    usable: UsableFilter,
    lift_se: float,
    after: WhitenessReport | None,
    expected: Expected | None,
) -> None:
    """TuningWarning for a lift beyond the estimate's uncertainty, a filter the log
    cannot validate, or innovation tests that fail by more than the uncertainty explains.

    ``lift_se`` is the largest standard error of Q along the directions that may be
    lifted: a lift within WEAK_K_SIGMA of them stays inside what the data allow.
    """
    if usable.q_lift > WEAK_K_SIGMA * lift_se or not usable.margin_met:
        lines = [line for line in usable.describe() if not line.startswith("R's")]
        warn(
            "the tuned filter needed an adjustment to be usable: " + "; ".join(lines) + ".",
            TuningWarning,
        )
    if after is not None and expected is not None:
        failed = _failed_tests(after, expected)
        if failed:
            warn(
                f"the tuned filter's innovations on the log are {failed}: more than the "
                "estimate's own uncertainty explains, so the model (F, H, G) or the structure "
                "may not fit the data; see report.after and report.plot_autocorrelation().",
                TuningWarning,
            )
