"""Third-order-moment estimator (3-OM) and the plain augmented EKF.

References
----------
P. Wiberg, L. Powell, B. Ljungquist, the third-order-moment parameter
estimator, IEEE Transactions on Automatic Control (2000), as cited by the
SYSID 2009 paper below.
J. Duník, M. Šimandl, O. Straka, "Methods for estimating state and measurement
noise covariance matrices: aspects and comparison", SYSID 2009 (why the plain
EKF cannot identify Q).

The recursion augments the state with ``theta`` (free parameters of ``Q`` and
``R``) and carries, besides ``P_x``, ``P_xtheta`` and ``P_theta``, the third
moments ``M(i) = E[theta~_i x~ x~^T]``. In the measurement update (right-hand
sides at ``k|k-1``; ``dQ_j``, ``dR_j`` the Jacobians of the parametrisation)::

    e = z - H x;  S = H P_x H^T + R;  K = P_x H^T S^-1;  A = I - K H
    N(i) = sum_j P_theta[i, j] dR_j;      G(i) = H M(i) H^T + N(i)
    C = P_xtheta^T H^T
    theta_i  += (C S^-1 e)_i + 1/2 tr(S^-1 G(i) S^-1 (e e^T - S))
    P_theta  -= C S^-1 C^T + 1/2 [tr(S^-1 G(i) S^-1 G(j))]_ij
    P_xtheta[:, i] = A (P_xtheta[:, i] + M(i) H^T S^-1 e) - K N(i) S^-1 e
    M(i)      = A M(i) A^T + K N(i) K^T
    x += K e;  P_x = A P_x A^T + K R K^T

and in the time update ``x = F x + B u``, ``P_x = F P_x F^T + G Q G^T``,
``P_xtheta = F P_xtheta``, ``M(i) = F M(i) F^T + G (sum_j P_theta[i, j] dQ_j) G^T``,
``P_theta += Q_theta``. With ``theta`` and ``P_theta`` frozen the increments
are ``P_theta`` times the score of the Kalman filter's log-likelihood (tested
against finite differences), so 3-OM is a recursive Gauss-Newton maximum
likelihood estimator. The quadratic term is what lets it learn ``Q`` and ``R``
rather than only their ratio; the slide-literal variant drops it. Without
third moments (``M = 0``, ``N = 0``) and the quadratic term the recursion is
the plain augmented EKF, whose ``P_xtheta`` stays zero from a zero start:
``theta`` never moves.

Missing measurements (NaN) skip the measurement update of their sample; a partly
measured vector is updated with its measured entries only, i.e. on ``E z``, ``E H``,
``E D``, ``E R E^T`` and ``E dR_j E^T`` with ``E`` the rows of the identity that pick
them, which is the update above with ``S^-1`` replaced by ``W = E^T (E S E^T)^-1 E`` and
the missing innovations by zero (how the batched kernels mask it, see
:func:`._threeom_kernels._observed_inverse`). A gap-free log takes the unmasked update.

Divergence is checked after every step: NaN/inf, an indefinite ``P_theta``,
``Q(theta)`` or ``R(theta)``, a non-positive innovation covariance, or a
finite runaway: ``tr R`` or ``||H||^2 tr(G Q G^T)`` above
:data:`PLAUSIBILITY_BAND` times the mean square of the measurements (no noise
can be a million times larger than the data it produced).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, cast

import numpy as np
from numpy.typing import ArrayLike

from .._arguments import as_initial_state, as_inputs
from .._batching import Batch
from .._gain import usable_filter
from .._linalg import FloatArray, boundary_mask, smallest_eigenvalues
from .._model import (
    LinearModel,
    NoiseStructure,
    ResolvedStructure,
    check_model,
    resolve_noise_structure,
)
from .._parametrisation import MatrixParametrisation, Parametrisation
from .._psd_lstsq import onto_cone
from .._result import BoolArray, ThreeOMEstimate, Trajectory
from .._threads import blas_limited
from .._uncertainty import relative_standard_errors, warn_short_log
from .._validation import (
    as_covariance,
    as_matrix,
    as_time_series,
    check_informative,
    data_scale,
    root_mean_square,
)
from .._warnings import warn
from ..exceptions import (
    CovarianceError,
    DataError,
    DivergenceError,
    DivergenceWarning,
    IndefiniteEstimateWarning,
    ModelError,
    NoiseCovError,
    ShortLogWarning,
)
from ._design import DEFAULT_RANK_RTOL, cm_design, default_n_lags, unidentifiable_error
from ._registry import Data, Estimator, Options, documented, make_options, register
from ._threeom_kernels import (
    PLAUSIBILITY_BAND,
    VARIANTS,
    Problem,
    RunOutput,
    State,
    initial_state,
    run_recursion,
)
from ._threeom_scalar import run_scalar

__all__ = [
    "EKF",
    "FAST_PATHS",
    "PLAUSIBILITY_BAND",
    "THREEOM",
    "VARIANT_NAMES",
    "RecursiveOptions",
    "ThreeOMOptions",
    "estimate_threeom",
    "frozen_score",
    "run_threeom",
]

Variant = Literal["3-om", "slide", "ekf"]

#: Human-readable names of the variants.
#: A parameter whose variance stays above this fraction of its prior learnt nothing.
NOTHING_LEARNT = 0.99

#: Let scalar models take the specialised recursion (the tests switch it off to compare).
FAST_PATHS = True

VARIANT_NAMES = {
    "3-om": "3-OM (third moments, quadratic term)",
    "slide": "slide-literal 3-OM (no quadratic innovation term)",
    "ekf": "plain augmented EKF",
}


def _parametrisations(
    model: LinearModel, structure: NoiseStructure | None, kind: Parametrisation
) -> tuple[MatrixParametrisation, MatrixParametrisation]:
    resolved = resolve_noise_structure(structure, model.n_noise, model.n_outputs)
    return (
        MatrixParametrisation(resolved.Q, kind, "Q"),
        MatrixParametrisation(resolved.R, kind, "R"),
    )


def frozen_score(
    model: LinearModel,
    measurements: ArrayLike,
    Q: ArrayLike,
    R: ArrayLike,
    *,
    x0: ArrayLike,
    P0: ArrayLike,
    structure: NoiseStructure | None = None,
    parametrisation: Parametrisation = "log",
) -> tuple[float, FloatArray]:
    """Exact Kalman log-likelihood and its gradient in ``theta`` (the testing hook of 3-OM).

    The 3-OM recursion with ``theta`` and ``P_theta = I`` frozen sums the score
    of the Kalman filter's prediction-error log-likelihood from ``(x0, P0)``;
    the tests compare it with finite differences. NaN entries of
    ``measurements`` are missing (the likelihood of the observed entries).

    Returns
    -------
    (float, (k,) ndarray)
        Log-likelihood and its gradient with respect to ``theta`` (log or
        linear coordinates).

    Examples
    --------
    >>> import numpy as np
    >>> from filterpy_noisecov import LinearModel, simulate
    >>> from filterpy_noisecov.estimators.threeom import frozen_score
    >>> model = LinearModel([[0.9]], [[1.0]])
    >>> z = simulate(model, 0.5, 1.0, 200, rng=0)
    >>> loglik, grad = frozen_score(model, z, 0.5, 1.0, x0=[0.0], P0=[[1.0]])
    >>> grad.shape
    (2,)
    """
    z = as_time_series(
        measurements, "measurements", model.n_outputs, channel_name="n_outputs", allow_missing=True
    )
    missing = np.isnan(z)
    param_Q, param_R = _parametrisations(model, structure, parametrisation)
    Q_arr = as_covariance(Q, "Q", model.n_noise)
    R_arr = as_covariance(R, "R", model.n_outputs, positive_definite=True)
    theta = np.concatenate([param_Q.initial(Q_arr), param_R.initial(R_arr)])
    k, n = theta.size, model.n_states
    problem = Problem(
        model,
        z[None],
        np.zeros((1, z.shape[0], model.n_inputs)),
        param_Q,
        param_R,
        np.zeros((k, k)),
        VARIANTS["3-om"],
        parametrisation == "linear",
        ~missing[None] if missing.any() else None,
    )
    start = as_initial_state(model, x0, ())
    P0_arr = as_covariance(P0, "P0", n)
    out = run_recursion(
        problem,
        initial_state(problem, theta, np.eye(k), start, P0_arr, np.zeros((n, k))),
        freeze=True,
    )
    return float(out.loglik[0]), np.asarray(out.score[0])


@dataclass(frozen=True)
class RecursiveOptions(Options):
    """Options of the recursive estimators (3-OM and the plain augmented EKF).

    Parameters
    ----------
    P0 : (n, n) array_like, optional
        Prior covariance of the state (identity).
    parametrisation : {"log", "linear"}, default "log"
        ``"log"``: log-variances (log-Cholesky for full matrices, ``exp`` of
        the coefficients of PSD basis matrices): positive by construction and
        robust; a singular guess starts from its eigenvalues raised to 1e-6 of
        the largest. ``"linear"``: the entries themselves, with the safeguard
        that keeps the joint covariance PSD.
    P_theta0 : (k, k) array_like, optional
        Prior covariance of ``theta`` in the chosen coordinates (identity).
    P_xtheta0 : (n, k) array_like, optional
        Prior cross covariance (zero); the joint prior must be PSD.
    Q_theta : (k, k) array_like, optional
        Random-walk covariance added to ``P_theta`` each step, to track slowly
        drifting covariances (zero: constant parameters).
    return_trajectory : bool, default False
        Keep ``theta_hat`` and ``P_theta`` after every measurement.
    """

    P0: ArrayLike | None = None
    parametrisation: Parametrisation = "log"
    P_theta0: ArrayLike | None = None
    P_xtheta0: ArrayLike | None = None
    Q_theta: ArrayLike | None = None
    return_trajectory: bool = False


@dataclass(frozen=True)
class ThreeOMOptions(RecursiveOptions):
    """Options of the third-order-moment estimator.

    Parameters
    ----------
    variant : {"3-om", "slide", "ekf"}, default "3-om"
        ``"3-om"``: the full recursion. ``"slide"``: the update printed in
        the SYSID 2009 slides, without the quadratic innovation term; it only
        learns the steady-state gain (the Q/R ratio), so its answer depends on
        the start. ``"ekf"``: the plain augmented EKF, which cannot learn Q or
        R (``theta`` stays put; also ``method="ekf"``).
    """

    variant: Variant = "3-om"


@blas_limited  # a recursion of small products: a second BLAS thread only waits
def run_threeom(model: LinearModel, data: Data, options: RecursiveOptions) -> ThreeOMEstimate:
    """The recursive estimators' entry function (see :func:`estimate_threeom`)."""
    variant = getattr(options, "variant", "ekf")
    check_model(model)
    model.require_discrete("the 3-OM estimator")
    model.require_noise_inputs("the 3-OM estimator")
    if not isinstance(variant, str) or variant not in VARIANTS:
        raise ModelError(f"variant must be one of {tuple(VARIANTS)}, got {variant!r}.")
    if options.Q0 is None or options.R0 is None:
        method = "ekf" if variant == "ekf" else "threeom"
        raise ModelError(f"method={method!r} needs initial guesses Q0 and R0.")
    batch = _measurement_batch(model, data.measurements)
    problem, state, priors = _set_up(model, data, options, batch, variant)
    keep = bool(options.return_trajectory)
    out = run_scalar(problem, state, keep_trajectory=keep) if FAST_PATHS else None
    if out is None:
        out = run_recursion(problem, state, keep_trajectory=keep)
    diverged = out.diverged_at >= 0
    if batch.single and diverged[0]:
        raise DivergenceError(
            f"the {VARIANT_NAMES[variant]} diverged at sample {int(out.diverged_at[0])}: "
            f"{out.reasons[0]}{_prior_advice(problem, state.x[0], priors['P0'], priors['R0'])}; "
            "try the log parametrisation, a smaller P_theta0 or better initial guesses."
        )
    if np.any(diverged):
        warn(
            f"the recursion diverged in {int(diverged.sum())} of {batch.n_runs} run(s) (first "
            f"reason: {out.reasons[int(np.argmax(diverged))]}); their Q and R are NaN, see "
            "result.diverged and result.diverged_at.",
            DivergenceWarning,
        )
    recorded = {
        "variant": variant,
        "parametrisation": options.parametrisation,
        "structure_Q": problem.param_Q.structure.kind,
        "structure_R": problem.param_R.structure.kind,
        **priors,
        "random_walk": bool(np.any(problem.Q_theta)),
        "x0_given": data.x0 is not None,
        "time_varying": model.is_time_varying,
    }
    return _result(problem, out, diverged, batch, variant, recorded)


def _measurement_batch(model: LinearModel, measurements: ArrayLike) -> Batch:
    """The checked measurements as a batch (a single log becomes a batch of one).

    NaN, None and masked entries are missing (NaN in the batch); infinities are refused.
    """
    z = as_time_series(
        measurements, "measurements", model.n_outputs, channel_name="n_outputs", allow_missing=True
    )
    batch = Batch.of(z)
    observed = _observed(batch.runs)
    if observed is not None:
        _check_observed(batch.runs, observed)
        data_scale(z, root_mean_square(batch.runs[observed]))  # refuses data beyond float64
    else:
        check_informative(z, "measurements")
        data_scale(z)  # refuses data whose covariances leave float64
    if model.n_steps is not None and z.shape[-2] > model.n_steps:
        raise ModelError(
            f"measurements have {z.shape[-2]} samples but the time-varying model only "
            f"{model.n_steps} steps."
        )
    return batch


def _observed(z: FloatArray) -> BoolArray | None:
    """Which entries of ``z`` were measured (None when all were: the gap-free path)."""
    missing = np.isnan(z)
    return ~missing if missing.any() else None


def _check_observed(z: FloatArray, observed: BoolArray) -> None:
    """A log with gaps (``(M, N, p)``): refuse a run with nothing measured, and an output
    whose measured values never change (a dead sensor, as :func:`check_informative` says
    for gap-free logs)."""
    runs, n_samples = z.shape[:2]
    samples = np.count_nonzero(observed.any(axis=2), axis=1)  # samples with a measured entry
    if np.any(samples == 0):
        run = int(np.argmin(samples))
        where, drop = (f" in run {run}", " or drop that run") if runs > 1 else ("", "")
        raise DataError(
            f"measurements are all missing (NaN, None or masked){where}: 0 of {n_samples} "
            f"samples observed, nothing to estimate from; pass a log with measured samples{drop}."
        )
    counts = np.count_nonzero(observed, axis=1)  # (runs, channels)
    lowest, highest = np.fmin.reduce(z, axis=1), np.fmax.reduce(z, axis=1)  # NaN-blind
    constant = (counts >= 2) & (lowest == highest)
    if np.any(constant):
        run, channel = (int(i) for i in np.argwhere(constant)[0])
        where = f" in run {run}" if runs > 1 else ""
        raise DataError(
            f"output {channel} of measurements is constant ({lowest[run, channel]:g}) over all "
            f"its {int(counts[run, channel])} observed samples{where}: a dead or saturated "
            "sensor carries no noise to estimate; drop that output (its row of H) or use a log "
            "where it works."
        )


def _set_up(
    model: LinearModel, data: Data, o: RecursiveOptions, batch: Batch, variant: str
) -> tuple[Problem, State, dict[str, FloatArray]]:
    """The validated recursion problem (NaN measurements missing), its initial state and
    the priors it started from."""
    zb = batch.runs
    observed = _observed(zb)
    raw_u = data.inputs
    u = as_inputs(model, raw_u, zb if raw_u is None or np.ndim(raw_u) == 3 else batch.original)
    ub = np.broadcast_to(u if u.ndim == 3 else u[None], (*zb.shape[:-1], model.n_inputs))
    param_Q, param_R = _parametrisations(model, o.structure, o.parametrisation)
    Q0 = as_covariance(cast(ArrayLike, o.Q0), "Q0", model.n_noise)  # checked not None
    R0 = as_covariance(cast(ArrayLike, o.R0), "R0", model.n_outputs, positive_definite=True)
    ResolvedStructure(param_Q.structure, param_R.structure).require_free_parameters()
    require_identifiable(model, param_Q, param_R, Q0, R0)
    theta0 = np.concatenate([param_Q.initial(Q0), param_R.initial(R0)])
    k = theta0.size
    if zb.shape[1] * model.n_outputs < k:
        raise DataError(
            f"3-OM needs at least as many scalar measurements as parameters: {zb.shape[1]} "
            f"sample(s) of {model.n_outputs} output(s) for {k} parameters; use a log of at least "
            f"{-(-k // max(model.n_outputs, 1))} samples."
        )
    if observed is not None:
        _require_observed(observed, k, batch.single)
    n = model.n_states
    P0 = np.eye(n) if o.P0 is None else as_covariance(o.P0, "P0", n)
    Pt0 = np.eye(k) if o.P_theta0 is None else as_covariance(o.P_theta0, "P_theta0", k)
    Pxt0 = (
        np.zeros((n, k))
        if o.P_xtheta0 is None
        else as_matrix(o.P_xtheta0, "P_xtheta0", (n, k), allow_scalar=True)
    )
    joint = np.block([[P0, Pxt0], [Pxt0.T, Pt0]])
    if np.linalg.eigvalsh(joint)[0] < -1e-12 * np.abs(joint).max():
        raise CovarianceError(
            "the joint prior [[P0, P_xtheta0], [P_xtheta0^T, P_theta0]] is not positive "
            "semidefinite; shrink P_xtheta0."
        )
    Qt = np.zeros((k, k)) if o.Q_theta is None else as_covariance(o.Q_theta, "Q_theta", k)
    linear = o.parametrisation == "linear"
    problem = Problem(
        model, zb, np.asarray(ub), param_Q, param_R, Qt, VARIANTS[variant], linear, observed
    )
    start = as_initial_state(model, data.x0, zb.shape[:1])
    state = initial_state(problem, theta0, Pt0, start, P0, Pxt0)
    return problem, state, {"Q0": Q0, "R0": R0, "P0": P0, "P_theta0": Pt0}


def _require_observed(observed: BoolArray, k: int, single: bool) -> None:
    """At least as many measured scalars as parameters in every run of a log with gaps."""
    values = np.count_nonzero(observed, axis=(1, 2))
    if np.all(values >= k):
        return
    run = int(np.argmin(values))
    n_samples, p = observed.shape[1:]
    samples = int(np.count_nonzero(observed[run].any(axis=1)))
    where = "" if single else f" in run {run}"
    raise DataError(
        f"3-OM needs at least as many observed scalar measurements as parameters: measurements"
        f"{where} have {int(values[run])} observed value(s) in {samples} of {n_samples} "
        f"sample(s) ({p} output(s)) for {k} parameters; use a longer log, one with fewer "
        "missing samples, or estimate fewer parameters (a NoiseStructure)."
    )


@documented(ThreeOMOptions)
def estimate_threeom(
    model: LinearModel,
    measurements: ArrayLike,
    *,
    inputs: ArrayLike | None = None,
    x0: ArrayLike | None = None,
    **options: Any,
) -> ThreeOMEstimate:
    """Estimate Q and R recursively with the third-order-moment estimator (3-OM).

    Works for time-invariant and time-varying models (``F``, ``H``, ``G``,
    ``B``, ``D`` with a leading time axis) and needs no stable ``F``. The
    estimate after the last sample is returned; ``return_trajectory`` also
    keeps ``theta_hat`` and ``P_theta`` after every measurement. ``Q0`` and
    ``R0`` are required: they set ``theta_hat`` at time 0.

    Parameters
    ----------
    model : LinearModel
    measurements : (N, p) or (n_runs, N, p) array_like
        A leading batch axis runs many logs at once, vectorised. NaN, None
        or masked entries are missing: a missing sample gets no measurement
        update (only the prediction), a partly measured one an update with
        its measured entries only; each run may have its own gaps.
    inputs : (N, m) or (n_runs, N, m) array_like, optional
        Known inputs (required when the model has ``B``/``D``).
    x0 : (n,) or (n_runs, n) array_like, optional
        Prior mean of the state (zeros).
    {options}

    Returns
    -------
    ThreeOMEstimate
        ``entries`` and ``standard_errors`` are in the linear coordinates of
        the structure (the entries of ``Q`` and ``R``), mapped from ``theta``
        and ``P_theta`` through the parametrisation's Jacobian.

    Raises
    ------
    DivergenceError
        A single log whose recursion produced NaN/inf, lost positive
        definiteness or ran away (batched runs are flagged in ``diverged``
        instead, with a :class:`DivergenceWarning`).
    IdentifiabilityError
        A time-invariant model whose structure the data cannot determine.
    DataError
        Fewer (observed) scalar measurements than parameters, a log (or run)
        with nothing measured, or an infinite measurement.

    Warns
    -----
    ShortLogWarning
        A parameter whose standard error is above half its size, or about
        which the data taught nothing (its variance stayed at its prior).

    Examples
    --------
    >>> import numpy as np
    >>> from filterpy_noisecov import LinearModel, simulate, estimate_threeom
    >>> model = LinearModel([[0.9]], [[1.0]])
    >>> z = simulate(model, 0.5, 1.0, 401, x0=[20.0], P0=[[0.1]], n_runs=500, rng=3)
    >>> est = estimate_threeom(model, z, Q0=1.0, R0=0.5, x0=[20.0], P0=[[1.0]])
    >>> est.Q.shape, bool(abs(est.Q.mean() - 0.57) < 0.05), bool(abs(est.R.mean() - 1.0) < 0.05)
    ((500, 1, 1), True, True)

    Missing samples are NaN (or None, or masked):

    >>> z[:, 1::10] = np.nan  # one sample in ten lost
    >>> gaps = estimate_threeom(model, z, Q0=1.0, R0=0.5, x0=[20.0], P0=[[1.0]])
    >>> gaps.notes[-1].split(";")[0]
    'missing measurements: 361 of 401 samples observed per run'
    """
    opts = cast(ThreeOMOptions, make_options("threeom", options))
    return run_threeom(model, Data(measurements, inputs, x0), opts)


def require_identifiable(
    model: LinearModel,
    param_Q: MatrixParametrisation,
    param_R: MatrixParametrisation,
    Q0: FloatArray,
    R0: FloatArray,
) -> None:
    """The rank test of the correlation method, for a time-invariant model.

    Whether the data can tell the parameters apart is a property of the
    model, not of the estimator: 3-OM on an unidentifiable structure would
    return its prior in the invisible directions (or diverge) instead of saying so.
    """
    if model.is_time_varying:
        return
    structure = ResolvedStructure(param_Q.structure, param_R.structure)
    try:
        gain = usable_filter(model, Q0, R0, n_samples=10**9).gain.filter_gain
    except NoiseCovError:
        return  # no stabilising gain to test with (an undetectable unstable mode)
    lags = default_n_lags(model)
    report = cm_design(model, gain, lags, structure).identifiability
    if not report.identifiable:
        raise unidentifiable_error(model, gain, lags, structure, report, DEFAULT_RANK_RTOL)


def _prior_advice(problem: Problem, x0: FloatArray, P0: FloatArray, R0: FloatArray) -> str:
    """A hint when the first measurement is far outside the prior (a common cause); only its
    measured entries count."""
    _, H, _, _, D = problem.model.at(0)
    e = problem.z[0, 0] - np.atleast_2d(x0)[0] @ H.T - problem.u[0, 0] @ D.T
    S = H @ P0 @ H.T + R0
    seen = problem.seen(0)
    if seen is not None:
        if not seen[0].any():
            return ""
        e, S = e[seen[0]], S[np.ix_(seen[0], seen[0])]
    nis = float(e @ np.linalg.solve(S, e))
    if nis <= 1e4:
        return ""
    return (
        f" (the first measurement is {np.sqrt(nis):.3g} standard deviations from the prior "
        "x0, P0: give x0 near the first measurement or a much larger P0)"
    )


def _entry_jacobian(
    param_Q: MatrixParametrisation, param_R: MatrixParametrisation, theta: FloatArray
) -> FloatArray:
    """``d entries / d theta`` for each run, ``(M, k, k)`` (block diagonal in Q and R)."""
    kq = param_Q.n_parameters
    runs, k = theta.shape
    jac = np.zeros((runs, k, k))
    for param, part in ((param_Q, slice(0, kq)), (param_R, slice(kq, k))):
        if param.n_parameters:
            _, dM = param.evaluate(theta[:, part])  # (M, k_part, m, m)
            jac[:, part, part] = np.swapaxes(param.structure.parameters(dM), 1, 2)
    return jac


def _result(
    problem: Problem,
    out: RunOutput,
    diverged: BoolArray,
    batch: Batch,
    variant: str,
    options: dict[str, Any],
) -> ThreeOMEstimate:
    """Assemble the estimate: Q, R, entries with their covariance, warnings."""
    param_Q, param_R = problem.param_Q, problem.param_R
    kq = param_Q.n_parameters
    with np.errstate(all="ignore"):  # a diverged run's theta may overflow; it becomes NaN
        Q = param_Q.evaluate(out.theta[:, :kq])[0]
        R = param_R.evaluate(out.theta[:, kq:])[0]
        jac = _entry_jacobian(param_Q, param_R, out.theta)
        covariance = jac @ out.P_theta @ np.swapaxes(jac, 1, 2)
        covariance = 0.5 * (covariance + np.swapaxes(covariance, 1, 2))
    Q = np.where(diverged[:, None, None], np.nan, Q)
    R = np.where(diverged[:, None, None], np.nan, R)
    structure = ResolvedStructure(param_Q.structure, param_R.structure)
    entries = np.concatenate(
        [param_Q.structure.parameters(Q), param_R.structure.parameters(R)], axis=1
    )
    Q, R, entries, cone_notes = _onto_cone(structure, Q, R, entries, diverged)
    notes = cone_notes + _gap_notes(problem.observed, batch.single)
    covariance = np.where(diverged[:, None, None], np.nan, covariance)
    se = np.sqrt(np.maximum(np.diagonal(covariance, axis1=1, axis2=2), 0.0))
    on_boundary = (_on_boundary(structure, Q, R, se) | bool(cone_notes)) & ~diverged
    ok = ~diverged
    if np.any(ok):
        stuck = _warn_nothing_learnt(
            structure.names, out.P_theta[ok], options["P_theta0"], int(ok.sum())
        )
        relative = relative_standard_errors(structure, entries[ok], se[ok])
        warn_short_log(
            structure.names, relative, np.broadcast_to(stuck, relative.shape), problem.z.shape[1]
        )
    trajectory = None
    pick = batch.pick
    if out.trajectory_theta is not None and out.trajectory_P is not None:
        trajectory = Trajectory(theta=pick(out.trajectory_theta), P_theta=pick(out.trajectory_P))

    return ThreeOMEstimate(
        Q=pick(Q),
        R=pick(R),
        method="ekf" if variant == "ekf" else "threeom",
        variant=VARIANT_NAMES[variant],
        options=options,
        parameter_names=param_Q.names + param_R.names,
        theta=pick(out.theta),
        n_samples=problem.z.shape[1],
        entry_names=structure.names,
        entries=pick(entries),
        parameter_covariance=pick(covariance),
        on_boundary=pick(on_boundary),
        notes=notes,
        theta_covariance=pick(out.P_theta),
        diverged=pick(diverged),
        diverged_at=pick(out.diverged_at),
        log_likelihood=pick(out.loglik),
        trajectory=trajectory,
        innovation_covariance=pick(out.innovation_covariance),
        structure=structure,
    )


def _gap_notes(observed: BoolArray | None, single: bool) -> tuple[str, ...]:
    """How much of a log with gaps was measured (nothing for a gap-free log)."""
    if observed is None:
        return ()
    n_samples, p = observed.shape[1:]
    samples = np.count_nonzero(observed.any(axis=2), axis=1)
    values = np.count_nonzero(observed, axis=(1, 2))
    partial = np.count_nonzero(observed.any(axis=2) & ~observed.all(axis=2), axis=1)

    def span(counts: Any) -> str:
        low, high = int(counts.min()), int(counts.max())
        return f"{low}" if low == high else f"{low} to {high}"

    per = "" if single else " per run"
    text = f"missing measurements: {span(samples)} of {n_samples} samples observed{per}"
    if p > 1:
        text += f" ({span(values)} of {n_samples * p} values; {span(partial)} partly observed)"
    return (
        text + "; a missing sample gets no measurement update (the prediction carries the state "
        "and the covariances on), a partly observed one an update with its observed entries.",
    )


def _onto_cone(
    structure: ResolvedStructure,
    Q: FloatArray,
    R: FloatArray,
    entries: FloatArray,
    diverged: BoolArray,
) -> tuple[FloatArray, FloatArray, FloatArray, tuple[str, ...]]:
    """An indefinite estimate (possible when fixed entries or linear coordinates do not keep
    Q, R PSD) moved onto the PSD cone within the structure, with a warning and a note."""
    alive = ~diverged[:, None, None]  # a diverged run's NaN would stop LAPACK
    smallest, relative = smallest_eigenvalues(np.where(alive, Q, 0.0), np.where(alive, R, 0.0))
    indefinite = np.any(relative < -1e-12, axis=-1) & ~diverged
    if not np.any(indefinite):
        return Q, R, entries, ()
    moved, pulled = onto_cone(entries[indefinite], structure, entries[indefinite])
    entries = entries.copy()
    entries[indefinite] = moved
    Q_new, R_new = structure.split(entries)
    runs = np.nonzero(indefinite)[0][pulled]
    Q, R = Q.copy(), R.copy()
    Q[runs], R[runs] = Q_new[runs], R_new[runs]
    message = (
        f"the recursive estimate is indefinite in {int(indefinite.sum())} of {len(Q)} run(s) "
        f"(smallest eigenvalues Q {np.nanmin(smallest[indefinite, 0]):.3g}, R "
        f"{np.nanmin(smallest[indefinite, 1]):.3g}): the structure's fixed entries (or linear "
        "coordinates) do not keep it PSD, so it was moved onto the PSD cone along the line to "
        "a positive definite point of the structure (result.on_boundary); the standard errors "
        "are the recursion's. parametrisation='log' with a full or diagonal structure keeps "
        "the estimate PSD by construction."
    )
    warn(message, IndefiniteEstimateWarning)
    return Q, R, entries, (message,)


def _on_boundary(
    structure: ResolvedStructure, Q: FloatArray, R: FloatArray, se: FloatArray
) -> BoolArray:
    """Runs whose Q or R has an eigenvalue at zero (possible in linear coordinates)."""
    k_q = structure.Q.n_parameters
    flags = np.zeros(Q.shape[0], dtype=bool)
    for matrix, part in ((Q, se[:, :k_q]), (R, se[:, k_q:])):
        scale = np.nanmax(part, axis=1, initial=0.0) if part.size else np.zeros(len(matrix))
        clean = np.nan_to_num(matrix)
        flags |= boundary_mask(clean, np.nan_to_num(scale)).any(axis=-1)
    return flags


def _warn_nothing_learnt(
    names: tuple[str, ...], P_theta: FloatArray, prior: FloatArray, runs: int
) -> BoolArray:
    """ShortLogWarning for parameters whose posterior variance stayed at the prior's.

    Returns which parameters those are (they get no second, short-log warning).
    """
    post = np.diagonal(P_theta, axis1=1, axis2=2)
    base = np.maximum(np.diag(prior), 1e-300)
    stuck = np.asarray(np.all(post >= NOTHING_LEARNT * base, axis=0))
    if np.any(stuck):
        listed = ", ".join(n for n, s in zip(names, stuck, strict=True) if s)
        where = " in every run" if runs > 1 else ""
        warn(
            f"the data taught nothing about {listed}: the posterior variance stayed at "
            f"{100 * NOTHING_LEARNT:.0f} % of the prior or more{where}, so the estimate is the "
            "initial guess; check that H and G let the measurements see it, or use a longer log.",
            ShortLogWarning,
        )
    return stuck


#: The registry entries of the recursive estimators.
THREEOM = register(
    Estimator(
        "threeom",
        ThreeOMOptions,
        run_threeom,
        "third-order-moment estimator: recursive, also for time-varying models",
    )
)
EKF = register(
    Estimator(
        "ekf",
        RecursiveOptions,
        run_threeom,
        "plain augmented EKF (the counter-example: it cannot learn Q or R)",
    )
)
