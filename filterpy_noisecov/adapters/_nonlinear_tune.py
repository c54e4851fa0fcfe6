"""Tune a filterpy ``UnscentedKalmanFilter`` or ``ExtendedKalmanFilter`` from a measurement log.

:func:`estimate_nonlinear` maximises the filter's own innovation likelihood over
``Q`` and ``R`` (:mod:`filterpy_noisecov.estimators._nonlinear_mle`), started from
the filter's current ``Q``, ``R`` or from the correlation method on the filter's
linearisation (:mod:`filterpy_noisecov.estimators._nonlinear_start`), whichever
explains the log better. :func:`tune_nonlinear` (what :func:`tune` calls for these
filters) adds the innovation checks before and after and returns a tuned copy.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal

import numpy as np

from .._linalg import FloatArray
from .._model import CovarianceStructure, NoiseStructure, StructureSpec
from .._nonlinear_pass import ObservedSteps, PassOutput
from .._nonlinear_result import NonlinearMLEEstimate, NonlinearTuningReport
from .._result import IdentifiabilityReport
from .._threads import blas_limited
from .._uncertainty import relative_standard_errors, warn_short_log
from .._validation import as_float_array
from .._warnings import warn
from ..estimators._nonlinear_mle import (
    Fit,
    NonlinearProblem,
    at_zero,
    curvature,
    describe,
    entry_covariance,
    flatness_report,
    maximise,
)
from ..estimators._nonlinear_start import starting_point
from ..exceptions import (
    ConvergenceWarning,
    DataError,
    DimensionError,
    FlatLikelihoodWarning,
    ModelError,
    TuningWarning,
)
from ._logs import as_measurement_log, start_of_log
from ._nonlinear import NonlinearFilter, read_nonlinear_filter, tuned_copy
from ._nonlinear_checks import diagnose, failed_tests

__all__ = ["estimate_nonlinear", "tune_nonlinear"]

Start = Literal["auto", "filter", "cm"]
QStructure = Literal["full", "diagonal", "scale", "factor"]


def _noise_input(Q: FloatArray, q_structure: Any) -> tuple[FloatArray, StructureSpec, FloatArray]:
    """``G``, the structure of ``Q`` in ``G``'s coordinates and the guess there."""
    named = q_structure if isinstance(q_structure, str) else None
    if named in ("scale", "factor"):
        w, v = np.linalg.eigh(Q)
        keep = w > 1e-12 * max(float(w.max()), 0.0)
        if not np.any(keep):
            raise ModelError(
                f"q_structure={q_structure!r} takes its shape from the filter's Q, which is zero; "
                "set kf.Q to the shape you want (e.g. Q_discrete_white_noise(..., var=1))."
            )
        G = v[:, keep] * np.sqrt(w[keep])
        r = G.shape[1]
        spec: StructureSpec = (
            CovarianceStructure.from_basis(np.eye(r)[None], "Q") if named == "scale" else "full"
        )
        return G, spec, np.eye(r)
    return np.eye(Q.shape[0]), q_structure, Q


def _measurements(zs: Any, p: int) -> FloatArray:
    """``(n_runs, N, p)``: one log (array, list, Saver) or a stack of logs."""
    if isinstance(zs, np.ndarray) and zs.dtype != object and zs.ndim == 3 and zs.shape[2] == p:
        if zs.shape[1] == p and zs.shape[2] == 1:  # (N, p, 1) columns of one log
            return as_measurement_log(zs, p)[None]
        z = as_float_array(zs, "zs", allow_missing=True)
        if np.isinf(z).any():
            raise DataError("zs has infinite values; mark a missing measurement as NaN.")
        if z.shape[1] == 0:
            raise DataError("zs holds 0 steps; pass the log of at least one step.")
        if not np.all(np.isnan(z) == np.isnan(z[:1])):
            raise DataError(
                "the logs of a batch (n_runs, N, p) must miss the same entries (their NaN "
                "patterns differ); estimate the logs one by one."
            )
        return z
    return as_measurement_log(zs, p)[None]


def _controls(nl: NonlinearFilter, us: Any, n_steps: int) -> FloatArray | None:
    raw = getattr(nl.filter, "B", None)
    B = np.asarray(0.0 if raw is None else raw, dtype=np.float64)
    has_b = B.ndim == 2 and bool(np.any(B))
    if us is None:
        if nl.kind == "ekf" and has_b:
            raise DimensionError(
                f"kf.B is set but us is None; pass the controls of every step, shape "
                f"({n_steps}, {np.shape(B)[1]})."
            )
        return None
    if nl.kind == "ukf":
        raise ModelError(
            "us is for an ExtendedKalmanFilter's B; an UnscentedKalmanFilter's controls go into "
            "fx (use a closure that reads them, or fold them into the state)."
        )
    if not has_b:
        raise DimensionError("us was given but kf.B is not a nonzero (dim_x, dim_u) array.")
    u = as_measurement_log(us, int(np.shape(B)[1]), "us", allow_missing=False)
    if u.shape[0] != n_steps:
        raise DimensionError(f"us has {u.shape[0]} steps but zs has {n_steps}.")
    return u


def _start_state(kf: Any, zs: Any, n: int) -> tuple[FloatArray, FloatArray]:
    x0, P0 = start_of_log(kf, zs)
    if x0.shape != (n,) or P0.shape != (n, n):
        raise DimensionError(f"kf.x and kf.P must have {n} and ({n}, {n}) entries.")
    if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(P0))):
        raise DataError("kf.x or kf.P contains NaN or infinite values; give the start of the log.")
    return x0, 0.5 * (P0 + P0.T)


def _check_options(start: Any, max_iterations: Any, tolerance: Any, predict_first: Any) -> None:
    if start not in ("auto", "filter", "cm"):
        raise ModelError(
            f"start must be 'auto', 'filter' (the filter's own Q, R) or 'cm' (the correlation "
            f"method on the filter's linearisation), got {start!r}."
        )
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, (int, np.integer)):
        raise ModelError(f"max_iterations must be a positive integer, got {max_iterations!r}.")
    if max_iterations < 1:
        raise ModelError(f"max_iterations must be a positive integer, got {max_iterations!r}.")
    if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float)) or not tolerance > 0:
        raise ModelError(f"tolerance must be a positive number, got {tolerance!r}.")
    if not isinstance(predict_first, bool):
        raise ModelError(f"predict_first must be True or False, got {predict_first!r}.")


@blas_limited  # small matrices in a loop over time: a second BLAS thread only waits
def estimate_nonlinear(
    kf: Any,
    zs: Any,
    *,
    HJacobian: Callable[..., Any] | None = None,
    Hx: Callable[..., Any] | None = None,
    us: Any = None,
    q_structure: QStructure | StructureSpec = "full",
    r_structure: StructureSpec = "full",
    start: Start = "auto",
    vectorized: bool = False,
    predict_first: bool = False,
    max_iterations: int = 50,
    tolerance: float = 1e-4,
) -> NonlinearMLEEstimate:
    """Maximum-likelihood ``Q`` and ``R`` of a UKF or EKF from its innovations on a log.

    Maximises ``sum_k -1/2 (log det S_k + y_k^T S_k^-1 y_k + p_k log 2 pi)`` of the
    filter's own innovations ``y_k`` and their covariances ``S_k`` (missing steps and
    entries skipped) by Fisher scoring with finite-difference sensitivities; standard
    errors from the curvature. See :func:`tune_nonlinear` for the arguments.

    Parameters
    ----------
    kf : filterpy UnscentedKalmanFilter or ExtendedKalmanFilter
        Never modified.
    zs : (N, dim_z) array, list, Saver, or (n_runs, N, dim_z) array
        One log, or a stack of logs (the same missing entries) estimated side by side
        (Monte Carlo: with ``vectorized=True`` every run's passes share one batch).
    HJacobian, Hx, us, q_structure, r_structure, start, vectorized, predict_first
        As in :func:`tune_nonlinear`.
    max_iterations : int, default 50
        Most scoring iterations.
    tolerance : float, default 1e-4
        Stop when a step promises less log-likelihood than this.

    Returns
    -------
    NonlinearMLEEstimate
        ``entries`` and ``standard_errors`` (observed information by the delta method),
        ``log_likelihood``, ``n_passes``, ``start`` and ``start_candidates``,
        ``identifiability`` (the flat directions, if any).

    Warns
    -----
    FlatLikelihoodWarning
        The curvature vanishes along a direction of the entries (named).
    ConvergenceWarning
        The search stopped at ``max_iterations``.
    ShortLogWarning
        A standard error above half its parameter.

    Examples
    --------
    >>> import numpy as np
    >>> from filterpy.kalman import UnscentedKalmanFilter, MerweScaledSigmaPoints
    >>> from filterpy_noisecov import estimate_nonlinear
    >>> fx = lambda x, dt: 0.9 * x
    >>> hx = lambda x: x[..., :1] + 0.1 * x[..., :1] ** 3
    >>> ukf = UnscentedKalmanFilter(1, 1, 1.0, hx, fx, MerweScaledSigmaPoints(1, 0.5, 2.0, 0.0))
    >>> rng = np.random.default_rng(0); x, zs = 0.0, []
    >>> for _ in range(3000):
    ...     zs.append(x + 0.1 * x**3 + rng.normal(0, 0.5)); x = 0.9 * x + rng.normal(0, 0.7)
    >>> est = estimate_nonlinear(ukf, np.array(zs)[:, None], vectorized=True)
    >>> bool(abs(est.Q[0, 0] - 0.49) < 3 * est.standard_errors[0])
    True
    """
    nl = read_nonlinear_filter(kf, HJacobian=HJacobian, Hx=Hx, vectorized=vectorized)
    _check_options(start, max_iterations, tolerance, predict_first)
    z = _measurements(zs, nl.p)
    runs, N, p = z.shape
    steps = ObservedSteps.of(z[0])
    if steps.n_values == 0:
        raise DataError("zs has no observed value (all missing); pass a log.")
    u = _controls(nl, us, N)
    if u is not None and predict_first:
        raise ModelError(
            "predict_first=True with controls us: the first predict has no control of its own; "
            "give kf.x, kf.P as the prior of zs[0] (predict_first=False)."
        )
    x0, P0 = _start_state(kf, zs if runs == 1 else z[0], nl.n)
    G, q_spec, Qw0 = _noise_input(nl.Q, q_structure)
    structure = NoiseStructure(Q=q_spec, R=r_structure).resolve(G.shape[1], p)
    structure.require_free_parameters()
    if steps.n_values <= structure.n_parameters:
        raise DataError(
            f"{steps.n_values} measured values are too few for {structure.n_parameters} "
            "parameters; use a longer log or fewer free entries."
        )

    def passes(
        Q: FloatArray, R: FloatArray, which: np.ndarray, linearise: bool = False
    ) -> PassOutput:
        m = Q.shape[0]
        return nl.run(
            z[which],
            steps,
            np.broadcast_to(x0, (m, nl.n)),
            np.broadcast_to(P0, (m, nl.n, nl.n)),
            Q,
            R,
            u=u,
            predict_first=predict_first,
            linearise=linearise,
        )

    problem = NonlinearProblem(passes, structure, G, steps, nl.batch is not None)
    theta, first, labels, candidates, notes = starting_point(
        problem, nl.R, nl.name, Qw0, runs, start, passes
    )
    fit = maximise(problem, theta, first, max_iterations=max_iterations, tolerance=tolerance)
    return _result(problem, nl, fit, labels, candidates, notes, z)


def _one(values: FloatArray) -> Any:
    return float(values[0]) if values.shape[0] == 1 else np.asarray(values)


def _result(
    problem: NonlinearProblem,
    nl: NonlinearFilter,
    fit: Fit,
    labels: list[str],
    candidates: list[tuple[str, Any]],
    notes: list[str],
    z: FloatArray,
) -> NonlinearMLEEstimate:
    """Entries, the observed information by the delta method, flatness and convergence."""
    runs, k = fit.theta.shape
    structure = problem.structure
    info_theta = curvature(problem, fit)
    jac = problem.jacobian(fit.theta)
    entries = problem.entries(fit.theta)
    names = structure.names
    reports: list[IdentifiabilityReport] = []
    cov = np.full((runs, k, k), np.nan)
    info = np.full((runs, k, k), np.nan)
    zeros = at_zero(problem, fit, info_theta)
    for r in range(runs):
        free = np.flatnonzero(~zeros[r])  # a variance at zero is not a flat direction
        block = np.ix_(free, free)
        report = flatness_report(info_theta[r][block], jac[r][block], tuple(names[i] for i in free))
        reports.append(report)
        cov[r][block], info[r][block] = entry_covariance(
            info_theta[r][block], jac[r][block], not report.identifiable
        )
    if np.any(zeros):
        which = [names[j] for j in np.flatnonzero(zeros.any(axis=0))]
        where = "" if runs == 1 else f" in {int(zeros.any(axis=1).sum())} run(s)"
        notes.append(
            f"{', '.join(which)} went to (near) zero{where}: the likelihood is highest there "
            "(the data show no such noise); no standard error for it (its interval is "
            "one-sided, [0, upper]), the others' are those of the fit with it at zero."
        )
    flat = [r for r in reports if not r.identifiable]
    if flat:
        lines = describe(flat[0])
        where = "" if runs == 1 else f" in {len(flat)} of {runs} runs"
        warn(
            f"the likelihood of the {nl.name} is flat{where} along "
            + "; ".join(lines[:4])
            + ": the log cannot tell these parameters apart, so their standard errors are NaN "
            "and the estimate along that direction is arbitrary. Fix: fewer free parameters "
            "(q_structure='scale' or 'diagonal', r_structure='diagonal', or known entries: a "
            "matrix with numbers fixed and NaN for the free ones), or a longer, more exciting "
            "log.",
            FlatLikelihoodWarning,
        )
        notes.append(f"the likelihood is flat{where}: see identifiability.")
    if not np.all(fit.converged):
        warn(
            f"the likelihood search did not converge in {int((~fit.converged).sum())} of {runs} "
            f"run(s) within {int(fit.iterations.max())} iterations; see result.converged.",
            ConvergenceWarning,
        )
    se = np.sqrt(np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0))
    ok = np.all(np.isfinite(se), axis=1)
    if np.any(ok):
        relative = relative_standard_errors(structure, entries[ok], se[ok])
        warn_short_log(names, relative, np.zeros(relative.shape, dtype=bool), z.shape[1])
    Qw, R = problem.matrices(fit.theta)
    loglik = fit.log_likelihood
    n_obs = np.full(runs, problem.steps.n_values)
    samples = int(problem.steps.observed.any(axis=1).sum())
    single = runs == 1

    def pick(a: Any) -> Any:
        return a[0] if single else a

    theta_names = problem.param_Q.names + problem.param_R.names
    return NonlinearMLEEstimate(
        Q=pick(Qw),
        R=pick(R),
        method="mle",
        variant=f"{nl.kind.upper()} innovation likelihood, Fisher scoring",
        options={"start": labels[0] if single else tuple(labels)},
        parameter_names=theta_names,
        theta=pick(fit.theta),
        n_samples=z.shape[1],
        entry_names=names,
        entries=pick(entries),
        parameter_covariance=pick(cov),
        on_boundary=pick(zeros.any(axis=1)),
        notes=tuple(notes),
        structure=structure,
        log_likelihood=pick(loglik),
        aic=pick(2.0 * k - 2.0 * loglik),
        bic=pick(k * np.log(max(samples, 1)) - 2.0 * loglik),
        converged=pick(fit.converged),
        iterations=pick(fit.iterations),
        at_zero=pick(zeros),
        variances=problem.is_log.copy(),
        information=pick(info),
        n_observed=pick(n_obs),
        n_evaluations=problem.n_evaluations,
        filter_kind=nl.kind,
        vectorized=nl.batch is not None,
        n_passes=problem.n_passes,
        start=labels[0] if single else tuple(labels),
        start_log_likelihood=_start_ll(candidates, labels),
        start_candidates=tuple(candidates),
        identifiability=reports[0] if single else tuple(reports),
        noise_input=problem.noise_input,
    )


def _start_ll(candidates: list[tuple[str, Any]], labels: list[str]) -> Any:
    values = dict(candidates)
    out = np.array(
        [np.atleast_1d(values[label])[i] for i, label in enumerate(labels)], dtype=np.float64
    )
    return float(out[0]) if out.size == 1 else out


def tune_nonlinear(
    kf: Any,
    zs: Any,
    *,
    HJacobian: Callable[..., Any] | None = None,
    Hx: Callable[..., Any] | None = None,
    us: Any = None,
    q_structure: QStructure | StructureSpec = "full",
    r_structure: StructureSpec = "full",
    start: Start = "auto",
    vectorized: bool = False,
    predict_first: bool = False,
    max_iterations: int = 50,
    tolerance: float = 1e-4,
) -> tuple[Any, NonlinearTuningReport]:
    """Tune a UKF or EKF: maximum-likelihood ``Q``, ``R`` and a tuned copy of the filter.

    Parameters
    ----------
    kf : filterpy.kalman.UnscentedKalmanFilter or ExtendedKalmanFilter
        Or an object with their attributes. Its ``Q``, ``R`` are the guess, ``x``, ``P``
        the prior of ``zs[0]`` (or, with ``predict_first``, the state one ``predict``
        before it). Never modified, also when tuning raises.
    zs : (N, dim_z) array, list of measurements, or filterpy Saver
        One measurement per cycle; ``None``, a NaN row or NaN entries are missing
        (a partly observed step updates with its observed entries).
    HJacobian, Hx : callable
        EKF only: the functions of ``ekf.update(z, HJacobian, Hx)``.
    us : (N, dim_u) array_like, optional
        EKF only: the controls of ``predict(u)`` (with ``kf.B``).
    q_structure : {"full", "diagonal", "scale", "factor"} or structure spec
        As for a linear filter: ``"scale"`` estimates one factor on ``kf.Q`` (the
        ``var`` of ``Q_discrete_white_noise``), ``"factor"`` a full ``Qw`` in
        ``Q = G Qw G^T`` on the range of ``kf.Q``; a NaN pattern fixes known entries.
    r_structure : {"full", "diagonal"} or structure spec
    start : {"auto", "filter", "cm"}, default "auto"
        ``"filter"``: from the filter's ``Q``, ``R``. ``"cm"``: from the time-varying
        correlation method on the filter's own linearisation along its trajectory
        (one pass of the filter, no more). ``"auto"``: both, the better likelihood.
    vectorized : bool, default False
        Run the filter as numpy over batches (many parameter sets per pass): the
        UKF's ``fx(X, dt)`` and ``hx(X)`` (or the EKF's ``HJacobian``, ``Hx``) are
        then called with an ``(M, n)`` stack of states and must return ``(M, n)``,
        ``(M, p)`` (``(M, p, n)`` for ``HJacobian``). Needs filterpy's
        ``MerweScaledSigmaPoints`` and plain means/residuals (UKF) or the stock
        linear ``predict`` (EKF). The plain path calls the filter's own methods.
    predict_first : bool, default False
        ``kf.x``, ``kf.P`` are the state before a first ``predict`` (a loop
        ``predict(); update(z)`` from ``x[0|0]``).
    max_iterations : int, default 50
        Most scoring iterations.
    tolerance : float, default 1e-4
        Stop when a step promises less log-likelihood than this.

    Returns
    -------
    (filter, NonlinearTuningReport)
        The tuned deep copy (``Q``, ``R`` 2-D float, symmetric; ``x``, ``P`` as they
        were) and the report.

    Warns
    -----
    FlatLikelihoodWarning
        The likelihood is flat along a direction of ``(Q, R)`` (named).
    TuningWarning
        The tuned filter's standardised innovations fail the whiteness or NIS test.
    """
    est = estimate_nonlinear(
        kf,
        zs,
        HJacobian=HJacobian,
        Hx=Hx,
        us=us,
        q_structure=q_structure,
        r_structure=r_structure,
        start=start,
        vectorized=vectorized,
        predict_first=predict_first,
        max_iterations=max_iterations,
        tolerance=tolerance,
    )
    nl = read_nonlinear_filter(kf, HJacobian=HJacobian, Hx=Hx, vectorized=vectorized)
    z = _measurements(zs, nl.p)[0]
    steps = ObservedSteps.of(z)
    x0, P0 = _start_state(kf, zs, nl.n)
    u = _controls(nl, us, z.shape[0])
    G = np.asarray(est.noise_input)
    Q = G @ np.asarray(est.Q) @ G.T
    R = np.asarray(est.R)
    both = nl.run(
        np.stack([z, z]),
        steps,
        np.stack([x0, x0]),
        np.stack([P0, P0]),
        np.stack([nl.Q, Q]),
        np.stack([nl.R, R]),
        u=u,
        predict_first=predict_first,
    )
    passes = est.n_passes + (1 if nl.batch is not None else 2)
    before = diagnose(_part(both, 0), steps)
    after = diagnose(_part(both, 1), steps)
    if after is not None:
        failed = failed_tests(after)
        if failed:
            warn(
                f"the tuned filter's standardised innovations on the log are {failed}: the "
                "model (fx, hx) or the structure may not fit the data, or the filter's "
                "approximation is poor here; see report.after.",
                TuningWarning,
            )
    named = q_structure if isinstance(q_structure, str) else None
    report = NonlinearTuningReport(
        Q=0.5 * (Q + Q.T),
        R=0.5 * (R + R.T),
        estimate=est,
        standard_errors=est.standard_errors,
        q_scale=float(np.asarray(est.entries)[0]) if named == "scale" else None,
        iterations=int(est.iterations),
        converged=bool(est.converged),
        n_passes=passes,
        before=before,
        after=after,
    )
    return tuned_copy(nl, Q, R), report


def _part(out: PassOutput, i: int) -> PassOutput:
    """Parameter set ``i`` of a pass."""
    at = slice(i, i + 1)
    return PassOutput(
        out.log_likelihood[at], out.innovations[at], out.covariances[at], out.states[at]
    )
