"""Pieces shared by the filterpy and python-control adapters."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from .._innovations import SteadyStateGain, innovations, steady_state_gain
from .._linalg import FloatArray, project_psd
from .._model import LinearModel, NoiseStructure
from .._result import CMEstimate, NoiseCovEstimate, _jsonable
from ..diagnostics import WhitenessReport, whiteness
from ..estimators.cm import burn_in_for, cm_parameter_covariance, estimate_cm
from ..estimators.threeom import estimate_threeom
from ..exceptions import IdentifiabilityError, ModelError, NoiseCovError

#: Eigenvalues of R below this fraction of its largest are raised to it for the gain only.
R_FLOOR = 1e-9
#: Share of the previous pass's covariances mixed into the next pass's gain (see refine_cm).
GAIN_MEMORY = 0.01


def gain_for(model: LinearModel, Q: FloatArray, R: FloatArray) -> SteadyStateGain:
    """Steady-state gain of PSD-projected covariances (R floored to stay invertible)."""
    Qp = project_psd(Q)
    Rp = project_psd(R)
    w, v = np.linalg.eigh(Rp)
    floor = R_FLOOR * max(float(w.max()), np.finfo(float).tiny)
    return steady_state_gain(model, Qp, (v * np.maximum(w, floor)) @ v.T)


@dataclass(frozen=True, eq=False)
class Refinement:
    """Outcome of :func:`refine_cm`: the last estimate and how it got there."""

    estimate: CMEstimate
    iterations: int
    converged: bool
    history: tuple[FloatArray, ...]
    standard_errors: FloatArray


def refine_cm(
    model: LinearModel,
    z: FloatArray,
    start: tuple[FloatArray, FloatArray],
    *,
    inputs: FloatArray | None,
    x0: FloatArray | None,
    structure: NoiseStructure | None,
    max_iterations: int,
    tolerance: float,
    n_lags: int | None,
    burn_in: int | None,
    constraint: str,
) -> Refinement:
    """CM with the given gain, then re-estimate with the steady-state gain of each
    (PSD-projected) estimate until no parameter moves by more than ``tolerance``
    of its own standard error, or ``max_iterations`` passes.

    The gain of the next pass uses ``Q_hat + 0.01 Q_prev`` and ``R_hat + 0.01 R_prev``
    (``Q_prev``, ``R_prev``: the covariances behind the current gain). A noisy
    first pass from a far-off filter often projects to a singular ``Q_hat``,
    whose open-loop gain would be useless (or unstable for an unstable ``F``);
    the 1 % memory keeps every gain stabilising and costs nothing at the fixed
    point (a 1 % change of Q or R barely moves the optimal gain).
    """
    if max_iterations < 1:
        raise ModelError(f"max_iterations must be >= 1, got {max_iterations!r}.")
    Q_prev, R_prev = (np.asarray(m, dtype=np.float64) for m in start)
    gain = steady_state_gain(model, Q_prev, R_prev)
    history = []
    previous: CMEstimate | None = None
    se = np.zeros(0)
    for iteration in range(1, max_iterations + 1):
        est = estimate_cm(
            model,
            z,
            filter_gain=gain.filter_gain,
            inputs=inputs,
            x0=x0,
            n_lags=n_lags,
            burn_in=burn_in,
            structure=structure,
            constraint=constraint,  # type: ignore[arg-type]
        )
        history.append(np.asarray(est.theta))
        se = np.sqrt(np.maximum(np.diag(cm_parameter_covariance(model, est)), 0.0))
        if previous is not None:
            change = np.abs(np.asarray(est.theta) - np.asarray(previous.theta))
            if np.all(change <= tolerance * np.maximum(se, 1e-300)):
                return Refinement(est, iteration, True, tuple(history), se)
        previous = est
        if iteration < max_iterations:
            Q_prev = project_psd(np.asarray(est.Q)) + GAIN_MEMORY * Q_prev
            R_prev = project_psd(np.asarray(est.R)) + GAIN_MEMORY * R_prev
            try:
                gain = steady_state_gain(model, Q_prev, R_prev)
            except NoiseCovError:
                return Refinement(est, iteration, False, tuple(history), se)
    assert previous is not None
    return Refinement(previous, max_iterations, max_iterations == 1, tuple(history), se)


def diagnose(
    model: LinearModel,
    z: FloatArray,
    Q: FloatArray,
    R: FloatArray,
    *,
    inputs: FloatArray | None,
    x0: FloatArray | None,
) -> WhitenessReport | None:
    """Whiteness and NIS of the steady-state filter of (Q, R) on the data (None if no gain)."""
    try:
        gain = gain_for(model, Q, R)
    except NoiseCovError:
        return None
    e = innovations(model, z, filter_gain=gain.filter_gain, inputs=inputs, x0=x0)
    closed = model.F - gain.predictor_gain @ model.H
    burn = burn_in_for(closed, e.shape[0])
    return whiteness(e, gain.innovation_covariance, burn_in=burn)


class Estimated(NamedTuple):
    """What :func:`run_estimator` found."""

    estimate: NoiseCovEstimate
    iterations: int
    converged: bool
    standard_errors: FloatArray


def run_estimator(
    model: LinearModel,
    z: FloatArray,
    method: str,
    Q0: FloatArray,
    R0: FloatArray,
    *,
    inputs: FloatArray | None,
    x0: FloatArray | None,
    P0: FloatArray | None,
    structure: NoiseStructure,
    max_iterations: int,
    tolerance: float,
    n_lags: int | None,
    burn_in: int | None,
    constraint: str,
    advice: str,
) -> Estimated:
    """The adapters' estimation step: refined CM or one 3-OM pass from (Q0, R0).

    An :class:`IdentifiabilityError` is re-raised with ``advice`` appended (what
    to change in the adapter's own terms).
    """
    if method == "cm":
        try:
            refined = refine_cm(
                model,
                z,
                (Q0, R0),
                inputs=inputs,
                x0=x0,
                structure=structure,
                max_iterations=max_iterations,
                tolerance=tolerance,
                n_lags=n_lags,
                burn_in=burn_in,
                constraint=constraint,
            )
        except IdentifiabilityError as exc:
            raise IdentifiabilityError(f"{exc} {advice}") from exc
        return Estimated(
            refined.estimate, refined.iterations, refined.converged, refined.standard_errors
        )
    if method == "threeom":
        est = estimate_threeom(
            model, z, Q0=Q0, R0=R0, x0=x0, P0=P0, inputs=inputs, structure=structure
        )
        return Estimated(
            est, 1, not bool(np.any(est.diverged)), np.asarray(est.theta_standard_errors)
        )
    raise ModelError(f"method must be 'cm' or 'threeom', got {method!r}.")


def make_report(
    model: LinearModel,
    z: FloatArray,
    found: Estimated,
    start: tuple[FloatArray, FloatArray],
    *,
    Q_out: FloatArray,
    inputs: FloatArray | None,
    x0: FloatArray | None,
    q_scale: float | None = None,
    diagnostics: bool = True,
) -> TuningReport:
    """Gains of the (PSD-projected) estimate and the before/after diagnostics on ``z``.

    ``Q_out`` is the tuned Q in the caller's coordinates; ``start`` the
    covariances the caller started from (in the model's coordinates).
    """
    est = found.estimate
    Q_model = np.asarray(project_psd(np.asarray(est.Q)))
    R_new = np.asarray(project_psd(np.asarray(est.R)))
    gain = gain_for(model, Q_model, R_new)
    return TuningReport(
        Q=Q_out,
        R=R_new,
        filter_gain=gain.filter_gain,
        predictor_gain=gain.predictor_gain,
        prior_covariance=gain.prior_covariance,
        estimate=est,
        iterations=found.iterations,
        converged=found.converged,
        standard_errors=found.standard_errors,
        before=diagnose(model, z, *start, inputs=inputs, x0=x0) if diagnostics else None,
        after=diagnose(model, z, Q_model, R_new, inputs=inputs, x0=x0) if diagnostics else None,
        q_scale=q_scale,
    )


@dataclass(frozen=True, eq=False)
class TuningReport:
    """What tuning found: the new Q and R, how they were obtained, and the diagnostics.

    Attributes
    ----------
    Q : (g, g) ndarray
        Tuned process-noise covariance in the filter's coordinates (the
        filter's own ``Q`` for filterpy; disturbance coordinates for
        python-control).
    R : (p, p) ndarray
        Tuned measurement-noise covariance.
    filter_gain, predictor_gain : ndarray
        Steady-state gains of the tuned covariances (filterpy's ``K`` is the
        filter gain; ``control.dlqe`` returns the predictor gain).
    prior_covariance : (n, n) ndarray
        Steady-state prior covariance ``P`` of the tuned filter.
    estimate : NoiseCovEstimate
        The last estimate (Q, R in the estimator's coordinates).
    iterations : int
        Estimation passes (re-estimation with the gain of the previous estimate).
    converged : bool
        True when the last pass changed no parameter by more than the
        tolerance times its standard error.
    standard_errors : (k,) ndarray
        Standard errors of the estimated parameters (CM: Bartlett's formula).
    before, after : WhitenessReport or None
        Innovation diagnostics of the original and the tuned steady-state filter
        on the same data.
    q_scale : float or None
        With ``q_structure="scale"``: the factor applied to the original ``Q``.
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

    def summary(self) -> str:
        """Readable report: estimate, passes, standard errors, before/after diagnostics."""
        lines = [
            f"Tuning: {self.iterations} estimation pass(es), "
            f"{'converged' if self.converged else 'NOT converged'}",
            "  Q =\n" + _indent(self.Q),
            "  R =\n" + _indent(self.R),
        ]
        if self.q_scale is not None:
            lines.append(f"  Q = {self.q_scale:.6g} x the original Q")
        names = self.estimate.parameter_names
        if len(self.standard_errors) == len(names):
            theta = np.atleast_1d(self.estimate.theta)
            lines.append("  parameters (standard error):")
            lines += [
                f"    {n:>16s} = {t:.6g} ({s:.3g})"
                for n, t, s in zip(names, theta, self.standard_errors, strict=True)
            ]
        if isinstance(self.estimate, CMEstimate):
            ident = self.estimate.identifiability
            lines.append(
                f"  identifiability: rank {ident.rank}/{ident.n_parameters}, "
                f"condition number {ident.condition_number:.3g}"
            )
        for label, report in (("before", self.before), ("after", self.after)):
            lines.append(f"  {label}: " + (report.summary() if report else "no stabilising gain"))
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dictionary."""
        return dict(
            _jsonable(
                {
                    "Q": self.Q,
                    "R": self.R,
                    "filter_gain": self.filter_gain,
                    "predictor_gain": self.predictor_gain,
                    "prior_covariance": self.prior_covariance,
                    "iterations": self.iterations,
                    "converged": self.converged,
                    "standard_errors": self.standard_errors,
                    "q_scale": self.q_scale,
                    "before": self.before.to_dict() if self.before else None,
                    "after": self.after.to_dict() if self.after else None,
                    "estimate": self.estimate.to_dict(),
                }
            )
        )

    def plot_autocorrelation(self, path: str | None = None) -> Any:
        """Figure of the innovation autocorrelation before and after tuning."""
        from ..diagnostics import plot_autocorrelation

        reports = {k: v for k, v in (("before", self.before), ("after", self.after)) if v}
        return plot_autocorrelation(reports, path)


def _indent(matrix: FloatArray) -> str:
    return "\n".join(
        "    " + line for line in np.array2string(np.asarray(matrix), precision=6).splitlines()
    )
