"""Correlation method (CM): autocovariance least squares on fixed-gain innovations.

References
----------
B. J. Odelson, M. R. Rajamani, J. B. Rawlings, "A new autocovariance
least-squares method for estimating noise covariances", Automatica 42 (2006).
J. Duník, M. Šimandl, "Estimation of state and measurement noise covariance
matrices by multi-step prediction", IFAC World Congress (2008) (the K = 0
predictor variant).
M. R. Rajamani, J. B. Rawlings, "Estimation of the disturbance structure from
data using semidefinite programming and optimal weighting", Automatica 45
(2009) (the PSD-constrained problem).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike

from .._autocovariance import AutocovarianceMap, check_lags
from .._gain import (
    burn_in_for,
    check_filter_gain,
    closed_loop_matrix,
    transient_left,
    usable_filter,
)
from .._identifiability import (
    Candidate,
    Vocabulary,
    candidate_fixes,
    counting_bound,
    describe_unidentifiable,
    rank_test,
    verified,
)
from .._innovations import as_initial_state, as_inputs, streamed_autocovariance
from .._linalg import FloatArray, min_eigenvalues, project_psd
from .._model import LinearModel, NoiseStructure, ResolvedStructure, resolve_noise_structure
from .._psd_lstsq import psd_constrained_lstsq
from .._result import CMEstimate, IdentifiabilityReport
from .._uncertainty import (
    BARTLETT_DECAY,
    BARTLETT_MAX_TAIL,
    BARTLETT_MAX_WORK,
    bartlett_parameter_covariance,
    bartlett_work,
    boundary_mask,
    relative_standard_errors,
    warn_boundary,
    warn_short_log,
)
from .._validation import (
    as_covariance,
    as_float_array,
    as_time_series,
    check_count,
    check_informative,
    check_model,
    data_scale,
)
from .._warnings import collected, reissue, warn
from ..exceptions import (
    ConvergenceWarning,
    DataError,
    DimensionError,
    IdentifiabilityError,
    IndefiniteEstimateWarning,
    ModelError,
    NoiseCovError,
    ShortLogWarning,
)

#: Most estimation passes of a refined CM.
DEFAULT_MAX_ITERATIONS = 5
#: Refinement stops when no parameter moved by more than this many standard errors.
DEFAULT_TOLERANCE = 0.25
#: Share of the previous pass's covariances mixed into the next pass's gain (see _refined).
GAIN_MEMORY = 0.01
#: Singular values below this fraction of the largest (column-scaled design) count as zero.
DEFAULT_RANK_RTOL = 1e-9

Constraint = Literal["psd", "none"]


def observability_index(model: LinearModel) -> int | None:
    """Smallest ``nu`` with ``rank [H; H F; ...; H F^(nu-1)] = n`` (``None`` if unobservable)."""
    n = model.n_states
    blocks = [model.H]
    for nu in range(1, n + 1):
        if np.linalg.matrix_rank(np.vstack(blocks)) == n:
            return nu
        blocks.append(blocks[-1] @ model.F)
    return None


def default_n_lags(model: LinearModel) -> int:
    """Default number of autocovariance lags for the correlation method.

    ``nu + 1`` with ``nu`` the observability index of ``(F, H)``, at least 2.
    Lags ``1 .. nu`` determine ``Fbar P H^T - K_p R`` and lag 0 the rest, so by
    Cayley-Hamilton no further lag adds identifiable information in the
    population; unweighted least squares gets noisier with many lags, so the
    default stays at this minimum. Unobservable models get ``n + 1``.

    Parameters
    ----------
    model : LinearModel

    Returns
    -------
    int

    Examples
    --------
    >>> from filterpy_noisecov import LinearModel, default_n_lags
    >>> default_n_lags(LinearModel([[0.9]], [[1.0]]))
    2
    >>> default_n_lags(LinearModel([[1.0, 1.0], [0.0, 1.0]], [[1.0, 0.0]]))  # nu = 2
    3
    """
    model.require_time_invariant("default_n_lags")
    nu = observability_index(model)
    return max(2, (model.n_states if nu is None else nu) + 1)


def default_burn_in(model: LinearModel, filter_gain: ArrayLike, n_samples: int) -> int:
    """Default number of innovations dropped at the start of each log.

    The smallest ``b`` with ``||Fbar^b||_2 <= 0.01`` (``Fbar = F - F L H``),
    capped at 10 % of the log. After ``b`` steps the start-up transient of the
    prediction-error covariance, ``Fbar^b (P0 - P) Fbar^bT``, is below 1e-4 of
    its initial size, and an initial-state error below 1 % of its size.

    Parameters
    ----------
    model : LinearModel
    filter_gain : (n, p) array_like
        Filter-form gain of the innovation filter.
    n_samples : int
        Samples per log.

    Returns
    -------
    int

    Examples
    --------
    >>> from filterpy_noisecov import LinearModel, default_burn_in
    >>> default_burn_in(LinearModel([[0.9]], [[1.0]]), [[0.2]], 401)  # 0.72^15 < 0.01
    15
    """
    L = check_filter_gain(model, filter_gain)
    return burn_in_for(closed_loop_matrix(model, L), int(n_samples))


@dataclass(frozen=True, eq=False)
class CMDesign:
    """Linear model ``vec C = A theta + offset`` of the autocovariances for one gain.

    Rows are the ``n_lags * p * p`` entries of ``C[0..n_lags-1]`` in C order
    (every entry of every lag, as in the reference ALS implementation).
    """

    matrix: FloatArray
    offset: FloatArray
    structure: ResolvedStructure
    filter_gain: FloatArray
    n_lags: int
    identifiability: IdentifiabilityReport
    model: LinearModel


def identifiability_report(
    matrix: FloatArray,
    names: tuple[str, ...],
    rtol: float = DEFAULT_RANK_RTOL,
    column_bounds: FloatArray | None = None,
) -> IdentifiabilityReport:
    """Rank test of a design matrix (see :func:`filterpy_noisecov._identifiability.rank_test`)."""
    return rank_test(matrix, names, rtol, column_bounds)


def cm_design(
    model: LinearModel,
    filter_gain: FloatArray,
    n_lags: int,
    structure: ResolvedStructure,
    *,
    rank_rtol: float = DEFAULT_RANK_RTOL,
) -> CMDesign:
    """Build the design matrix by Stein solves (one Schur form) and test its rank."""
    mapping = AutocovarianceMap(model, filter_gain, n_lags)
    C_Q, C_R, bounds = mapping.contributions(
        np.concatenate([structure.Q.basis, structure.Q.offset[None]]),
        np.concatenate([structure.R.basis, structure.R.offset[None]]),
    )
    matrix = np.concatenate([C_Q[:-1], C_R[:-1]]).reshape(structure.n_parameters, -1).T
    offset = C_Q[-1] + C_R[-1]
    k_q = structure.Q.n_parameters
    column_bounds = np.concatenate([bounds[:k_q], bounds[k_q + 1 : -1]])
    report = identifiability_report(matrix, structure.names, rank_rtol, column_bounds)
    return CMDesign(matrix, offset, structure, filter_gain, n_lags, report, model)


#: How the fixes of an unidentifiable structure are spelled for Python callers.
API_VOCABULARY = Vocabulary()


def unidentifiable_error(
    model: LinearModel,
    filter_gain: FloatArray,
    n_lags: int,
    structure: ResolvedStructure,
    report: IdentifiabilityReport | None,
    rank_rtol: float,
    vocabulary: Vocabulary = API_VOCABULARY,
) -> IdentifiabilityError:
    """The error for an unidentifiable structure, with fixes that were checked to work.

    ``report`` is None when the counting bound already rules the structure out
    (its design is then never built). Identifiability does not depend on the
    (stabilising) gain, so every candidate is checked with the same one.
    """
    full_lags = model.n_states + 1
    candidates = candidate_fixes(
        model, structure, report, n_lags, more_lags=full_lags if n_lags < full_lags else None
    )
    bound = counting_bound(model.n_states, model.n_outputs)

    def works(candidate: Candidate) -> bool:
        _, cand_model, cand_structure, lags = candidate
        design = cm_design(cand_model, filter_gain, lags, cand_structure, rank_rtol=rank_rtol)
        return design.identifiability.identifiable

    hints = tuple(verified(candidates, works, bound))
    message = describe_unidentifiable(
        report, structure.n_parameters, hints, vocabulary, bound=bound
    )
    context = {
        "model": model,
        "filter_gain": filter_gain,
        "n_lags": n_lags,
        "structure": structure,
        "rank_rtol": rank_rtol,
    }
    return IdentifiabilityError(message, report=report, hints=hints, context=context)


def resolve_gain(
    model: LinearModel,
    filter_gain: ArrayLike | None,
    Q0: ArrayLike | None,
    R0: ArrayLike | None,
    n_samples: int = 0,
) -> tuple[FloatArray, str, tuple[str, ...]]:
    """The innovation filter's gain, how it was chosen, and notes on what was adjusted.

    From guesses ``Q0``, ``R0`` the gain is their usable steady-state filter
    (:func:`filterpy_noisecov._gain.usable_filter`: ``R0`` floored, ``Q0`` lifted
    where it would leave a mode uncorrected), so singular guesses still start
    a stabilising filter.
    """
    if filter_gain is not None:
        if Q0 is not None or R0 is not None:
            raise ModelError(
                "pass either filter_gain or the initial guesses Q0 and R0, not both: the "
                "guesses only serve to compute a steady-state gain."
            )
        L = check_filter_gain(model, filter_gain)
        return L, "K = 0 predictor" if not np.any(L) else "given filter gain", ()
    if Q0 is None or R0 is None:
        raise ModelError(
            "the correlation method needs an innovation filter: pass filter_gain (filter form, "
            "e.g. np.zeros((n_states, n_outputs)) for the K = 0 predictor) or both Q0 and R0 "
            "(their steady-state Kalman gain is used)."
        )
    Q0_arr = as_covariance(Q0, "Q0", model.n_noise)
    R0_arr = as_covariance(R0, "R0", model.n_outputs)
    usable = usable_filter(model, Q0_arr, R0_arr, n_samples=max(n_samples, 1))
    notes = tuple(f"starting gain: {line}" for line in usable.describe() if "exceeds" not in line)
    return check_filter_gain(model, usable.gain.filter_gain), "steady-state gain of Q0, R0", notes


def _check_rank_rtol(rank_rtol: object) -> float:
    if isinstance(rank_rtol, bool) or not isinstance(rank_rtol, (int, float, np.floating)):
        raise ModelError(f"rank_rtol must be a number in (0, 1), got {rank_rtol!r}.")
    value = float(rank_rtol)
    if not 0.0 < value < 1.0:
        raise ModelError(f"rank_rtol must be in (0, 1), got {rank_rtol!r}.")
    return value


def _check_constraint(constraint: str) -> Constraint:
    if constraint not in ("psd", "none"):
        raise ModelError(f"constraint must be 'psd' or 'none', got {constraint!r}.")
    return constraint  # type: ignore[return-value]


def estimate_cm(
    model: LinearModel,
    measurements: ArrayLike,
    *,
    filter_gain: ArrayLike | None = None,
    Q0: ArrayLike | None = None,
    R0: ArrayLike | None = None,
    inputs: ArrayLike | None = None,
    x0: ArrayLike | None = None,
    n_lags: int | None = None,
    burn_in: int | None = None,
    structure: NoiseStructure | None = None,
    constraint: Constraint = "psd",
    rank_rtol: float = DEFAULT_RANK_RTOL,
    refine: bool = False,
    max_iterations: int = DEFAULT_MAX_ITERATIONS,
    tolerance: float = DEFAULT_TOLERANCE,
) -> CMEstimate:
    """Estimate Q and R by autocovariance least squares (the correlation method).

    The measurements run through a fixed-gain filter; the sample
    autocovariances of its innovations are linear in ``(Q, R)``
    (``C = A theta + offset``), and ``theta`` solves the least-squares fit.
    Any gain with ``F - K_p H`` stable gives consistent estimates; the variance
    depends on it (a gain near the optimal one is best).

    Parameters
    ----------
    model : LinearModel
        Discrete-time, time-invariant model.
    measurements : (N, p) or (n_runs, N, p) array_like
        Measurement log(s), time-first. A leading batch axis estimates every
        log separately in one vectorised call.
    filter_gain : (n, p) array_like, optional
        Filter-form gain ``L`` (filterpy's ``K``). Zeros give the K = 0
        predictor of Duník & Šimandl (needs a stable ``F``).
    Q0, R0 : array_like, optional
        Initial guesses; their steady-state filter gain is used. Give these or
        ``filter_gain``.
    inputs : (N, m) or (n_runs, N, m) array_like, optional
        Known inputs (required when the model has ``B``/``D``).
    x0 : (n,) or (n_runs, n) array_like, optional
        Prior state estimate ``x[0|-1]`` that starts the filter (zeros).
    n_lags : int, optional
        Lags ``0 .. n_lags - 1`` fitted; default :func:`default_n_lags`
        (observability index + 1, at least 2).
    burn_in : int, optional
        Innovations dropped at the start; default :func:`default_burn_in`
        (until ``||Fbar^b|| <= 0.01``, at most 10 % of the log).
    structure : NoiseStructure, optional
        Which entries of ``Q`` and ``R`` are free (default: both full).
    constraint : {"psd", "none"}, default "psd"
        ``"psd"`` returns the solution of the least squares constrained to
        ``Q >= 0, R >= 0`` (equal to the unconstrained one whenever that is
        PSD); ``"none"`` returns the unconstrained, unbiased solution (use it
        for Monte Carlo bias studies) and warns when it is indefinite. The
        unconstrained solution is always in the result.
    rank_rtol : float, default 1e-9
        Relative singular-value threshold of the identifiability test.
    refine : bool, default False
        Re-estimate with the steady-state gain of each estimate until no
        parameter moves by more than ``tolerance`` standard errors (the gain
        matters for the variance: far-off guesses give an unbiased but noisy
        first pass). Recommended for one log from rough guesses; it is what
        :func:`filterpy_noisecov.tune` and ``noisecov estimate`` do. Runs per
        log, so a batch of logs needs ``refine=False`` (one vectorised pass).
    max_iterations : int, default 5
        Most estimation passes when refining.
    tolerance : float, default 0.25
        Refinement stops when every parameter moved less than this many
        standard errors between two passes.

    Returns
    -------
    CMEstimate
        With ``passes`` (estimation passes made) and ``refinement_converged``.

    Raises
    ------
    IdentifiabilityError
        The structure has more free parameters than the data can determine;
        the message names the invisible parameter combinations and the
        structures that would work.
    UnstableFilterError
        ``F - K_p H`` is not stable (or K = 0 with an unstable ``F``).
    DataError, DimensionError, CovarianceError, ModelError
        Bad data, shapes, guesses or options.

    Examples
    --------
    >>> import numpy as np
    >>> from filterpy_noisecov import LinearModel, simulate, estimate_cm
    >>> model = LinearModel([[0.9]], [[1.0]])
    >>> z = simulate(model, 0.5, 1.0, 100_000, rng=0)
    >>> est = estimate_cm(model, z, filter_gain=[[0.2]])
    >>> np.round([est.Q[0, 0], est.R[0, 0]], 1)
    array([0.5, 1. ])
    """
    check_model(model)
    model.require_discrete("the correlation method")
    model.require_time_invariant("the correlation method")
    model.require_noise_inputs("the correlation method")
    z = as_time_series(measurements, "measurements", model.n_outputs, channel_name="n_outputs")
    n_samples = z.shape[-2]
    start_gain, gain_source, notes = resolve_gain(model, filter_gain, Q0, R0, n_samples)
    check_informative(z, "measurements")
    u = as_inputs(model, inputs, z)
    start = as_initial_state(model, x0, z.shape[:-2])
    _check_start(model, z, u, start)
    scale = data_scale(z)
    if scale != 1.0:  # exact (a power of two): the autocovariances stay inside float64
        z, u, start = z / scale, u / scale, start / scale
    lags = default_n_lags(model) if n_lags is None else check_lags(n_lags)
    fixed_burn = None if burn_in is None else check_count(burn_in, "burn_in", minimum=0)
    _check_constraint(constraint)
    refining = _check_refine(refine, z.ndim == 3)
    max_iterations = check_count(max_iterations, "max_iterations")
    tolerance = _check_tolerance(tolerance)

    def one_pass(L: FloatArray, source: str) -> CMEstimate:
        closed = closed_loop_matrix(model, L)
        burn = burn_in_for(closed, n_samples) if fixed_burn is None else fixed_burn
        if fixed_burn is None:
            _warn_capped_burn_in(closed, burn)
        n_used = n_samples - burn
        if n_used < 2 * lags:
            raise DataError(
                f"too few samples for the lags: {n_samples} samples, burn-in {burn}, so {n_used} "
                f"innovations remain but n_lags = {lags} needs at least {2 * lags}; use a longer "
                "log or fewer lags."
            )
        design = _design_or_raise(model, L, lags, structure, rank_rtol)
        C_hat = streamed_autocovariance(model, z, L, u, start, lags, burn)
        options = {
            "gain": source,
            "n_lags": lags,
            "burn_in": burn,
            "constraint": constraint,
            "rank_rtol": float(rank_rtol),
            "structure_Q": design.structure.Q.kind,
            "structure_R": design.structure.R.kind,
            "x0_given": x0 is not None,
            "inputs_given": inputs is not None,
            "refine": refining,
            "max_iterations": max_iterations,
            "tolerance": tolerance,
        }
        return solve_cm(
            design, C_hat, constraint, options, n_samples=n_samples, burn_in=burn, scale2=scale**2
        )

    if not refining:
        est = one_pass(start_gain, gain_source)
        if filter_gain is None and z.ndim == 2:
            notes += (
                "one pass with the gain of Q0, R0; refine=True re-estimates with the gain of "
                "the estimate (lower variance when the guesses are far off)",
            )
        return replace(est, notes=est.notes + notes)
    start_covariances = None
    if Q0 is not None and R0 is not None:  # resolve_gain has checked them
        start_covariances = (
            as_covariance(Q0, "Q0", model.n_noise),
            as_covariance(R0, "R0", model.n_outputs),
        )
    return _refined(
        model,
        one_pass,
        start_gain,
        gain_source,
        notes,
        max_iterations,
        tolerance,
        start_covariances,
    )


#: A first innovation this many times the data's RMS means x0 does not describe the log.
MAX_START_ERROR = 1e10


def _check_start(model: LinearModel, z: FloatArray, u: FloatArray, start: FloatArray) -> None:
    """Refuse an x0 so far from the data that its start-up transient would swamp the log."""
    first = z[..., 0, :] - start @ model.H.T - u[..., 0, :] @ model.D.T
    top = float(np.max(np.abs(z), initial=0.0))
    with np.errstate(over="ignore", invalid="ignore"):
        rms = top * float(np.sqrt(np.mean((z / top) ** 2))) if top > 0 else 0.0
        worst = float(np.max(np.abs(first), initial=0.0))
    if not np.isfinite(worst) or worst > MAX_START_ERROR * max(rms, np.finfo(float).tiny):
        raise DataError(
            f"x0 puts the first innovation at {worst:.3g}, more than {MAX_START_ERROR:.0e} times "
            f"the measurements' RMS ({rms:.3g}): the filter's start-up transient would swamp "
            "the estimate; give x0 near the state of the first measurement (default: zeros)."
        )


#: A default burn-in that leaves more than this share of the start-up transient warns.
BURN_IN_WARN = 0.1


def _warn_capped_burn_in(closed: FloatArray, burn: int) -> None:
    """ShortLogWarning when the capped default burn-in leaves much of the start-up transient."""
    left = transient_left(closed, burn)
    if left > BURN_IN_WARN:
        warn(
            f"the log is short for this filter's start-up: the default burn-in ({burn} samples, "
            f"10 % of the log) leaves {100 * left:.0f} % of the initial error "
            f"(||Fbar^{burn}|| = {left:.2g}); the estimate may be biased by x0: give x0 near the "
            "first state, a faster filter gain, or a longer log (burn_in=... to override).",
            ShortLogWarning,
        )


def _refined(
    model: LinearModel,
    one_pass: Callable[[FloatArray, str], CMEstimate],
    start_gain: FloatArray,
    gain_source: str,
    notes: tuple[str, ...],
    max_iterations: int,
    tolerance: float,
    start: tuple[FloatArray, FloatArray] | None,
) -> CMEstimate:
    """Re-estimate with the gain of each estimate until it stops moving (see estimate_cm).

    The gain of the next pass is the usable filter (R floored, stability
    margin, see :mod:`filterpy_noisecov._gain`) of ``Q_mean + 0.01 Q_prev`` and
    ``R_mean + 0.01 R_prev``: ``Q_mean`` averages the last two estimates (the
    estimate-then-gain map often overshoots, so plain iteration oscillates about
    its fixed point; the average converges), ``Q_prev``, ``R_prev`` are the
    covariances behind the current gain (``start``, e.g. ``Q0``, ``R0``, at
    first). A noisy first pass from a far-off filter often projects to a
    singular ``Q_hat``; the 1 % memory and the margin keep every gain
    stabilising and cost nothing at the fixed point. Only the last pass's
    warnings are issued.
    """
    gain, source = start_gain, gain_source
    history: list[FloatArray] = []
    previous: CMEstimate | None = None
    Q_prev, R_prev = (None, None) if start is None else start
    moved = np.inf
    for passes in range(1, max_iterations + 1):
        with collected() as caught:
            est = one_pass(gain, source)
        history.append(np.asarray(est.theta))
        if previous is not None:
            se = np.maximum(est.standard_errors, 1e-300)
            moved = float(np.max(np.abs(history[-1] - history[-2]) / se))
            if moved <= tolerance:
                break
        if passes == max_iterations:
            break
        Q_mean = est.Q if previous is None else 0.5 * (est.Q + previous.Q)
        R_mean = est.R if previous is None else 0.5 * (est.R + previous.R)
        previous = est
        Q_next = np.asarray(Q_mean) if Q_prev is None else Q_mean + GAIN_MEMORY * Q_prev
        R_next = np.asarray(R_mean) if R_prev is None else R_mean + GAIN_MEMORY * R_prev
        try:
            usable = usable_filter(
                model, Q_next, R_next, n_samples=est.n_samples, q_scale=_q_scale(est)
            )
        except NoiseCovError:
            break  # keep the last estimate; the loop did not converge
        Q_prev, R_prev = usable.Q, usable.R
        gain, source = usable.gain.filter_gain, "steady-state gain of the previous estimate"
    reissue(caught)
    converged = moved <= tolerance or max_iterations == 1
    if not converged:
        warn(
            f"the refinement did not converge in {len(history)} pass(es): the last pass moved "
            f"a parameter by {moved:.3g} standard errors (tolerance {tolerance:g}); the estimate "
            "may depend on the starting gain: pass max_iterations=... or better Q0, R0.",
            ConvergenceWarning,
        )
    return replace(
        est,
        variant=f"{gain_source}, refined",
        notes=est.notes + notes,
        passes=len(history),
        refinement_converged=converged,
        pass_history=tuple(history),
    )


def _q_scale(est: CMEstimate) -> float:
    """Largest standard error of the Q parameters (where a lift search starts)."""
    k_q = est.structure.Q.n_parameters
    se = np.asarray(est.standard_errors)[:k_q]
    return float(np.nanmax(se, initial=0.0)) if se.size else 0.0


def _check_refine(refine: object, batched: bool) -> bool:
    if not isinstance(refine, (bool, np.bool_)):
        raise ModelError(f"refine must be True or False, got {refine!r}.")
    if refine and batched:
        raise ModelError(
            "refine=True runs per log but measurements hold a batch of logs; loop over the runs "
            "(one estimate each), or use refine=False for one vectorised pass."
        )
    return bool(refine)


def _check_tolerance(tolerance: object) -> float:
    if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float, np.floating)):
        raise ModelError(
            f"tolerance must be a positive number of standard errors, got {tolerance!r}."
        )
    value = float(tolerance)
    if not (np.isfinite(value) and value > 0):
        raise ModelError(
            f"tolerance must be a positive number of standard errors, got {tolerance!r}."
        )
    return value


def estimate_cm_from_autocovariance(
    model: LinearModel,
    autocovariance: ArrayLike,
    *,
    filter_gain: ArrayLike,
    structure: NoiseStructure | None = None,
    constraint: Constraint = "psd",
    rank_rtol: float = DEFAULT_RANK_RTOL,
    n_used: int | None = None,
) -> CMEstimate:
    """Solve the CM least squares from given autocovariances ``C[0..n_lags-1]``.

    Use it with autocovariances computed elsewhere (logged innovations, or the
    exact population values of :func:`theoretical_autocovariance`, which give
    back the true ``Q`` and ``R`` when the structure is identifiable).

    Parameters
    ----------
    model : LinearModel
    autocovariance : (n_lags, p, p) or (n_runs, n_lags, p, p) array_like
        ``C[j] = E[e[k+j] e[k]^T]`` of the innovations of ``filter_gain``.
    filter_gain : (n, p) array_like
        Filter-form gain that produced the innovations.
    structure, constraint, rank_rtol
        As in :func:`estimate_cm`.
    n_used : int, optional
        Number of innovations behind the autocovariances (recorded only).

    Examples
    --------
    >>> from filterpy_noisecov import (LinearModel, theoretical_autocovariance,
    ...                                estimate_cm_from_autocovariance)
    >>> model = LinearModel([[0.9]], [[1.0]])
    >>> C = theoretical_autocovariance(model, 0.5, 1.0, filter_gain=[[0.2]], n_lags=2)
    >>> est = estimate_cm_from_autocovariance(model, C, filter_gain=[[0.2]])
    >>> round(float(est.Q[0, 0]), 12), round(float(est.R[0, 0]), 12)
    (0.5, 1.0)
    """
    check_model(model)
    model.require_discrete("the correlation method")
    model.require_time_invariant("the correlation method")
    L = check_filter_gain(model, filter_gain)
    C = as_float_array(autocovariance, "autocovariance")
    p = model.n_outputs
    if C.ndim not in (3, 4) or C.shape[-2:] != (p, p):
        raise DimensionError(
            f"autocovariance has shape {C.shape} but should be (n_lags, {p}, {p}) or "
            f"(n_runs, n_lags, {p}, {p})."
        )
    if not np.all(np.isfinite(C)):
        raise DataError("autocovariance contains NaN or infinite values.")
    lags = C.shape[-3]
    design = _design_or_raise(model, L, lags, structure, rank_rtol)
    options = {
        "gain": "given filter gain",
        "n_lags": lags,
        "burn_in": 0,
        "constraint": _check_constraint(constraint),
        "rank_rtol": float(rank_rtol),
        "structure_Q": design.structure.Q.kind,
        "structure_R": design.structure.R.kind,
    }
    used = 0 if n_used is None else int(n_used)
    return solve_cm(design, C, constraint, options, n_samples=used, burn_in=0)


def _design_or_raise(
    model: LinearModel,
    filter_gain: FloatArray,
    n_lags: int,
    structure: NoiseStructure | None,
    rank_rtol: float,
) -> CMDesign:
    resolved = resolve_noise_structure(structure, model.n_noise, model.n_outputs)
    if resolved.n_parameters == 0:
        raise ModelError("the structure has no free parameters: every entry of Q and R is fixed.")
    rtol = _check_rank_rtol(rank_rtol)
    bound = counting_bound(model.n_states, model.n_outputs)
    if resolved.n_parameters > bound:
        # No design can have full rank: say so before building it (it may be huge).
        raise unidentifiable_error(model, filter_gain, n_lags, resolved, None, rtol)
    design = cm_design(model, filter_gain, n_lags, resolved, rank_rtol=rtol)
    if not design.identifiability.identifiable:
        raise unidentifiable_error(
            model, filter_gain, n_lags, resolved, design.identifiability, rtol
        )
    return design


def _snap_to_cone(theta: FloatArray, structure: ResolvedStructure) -> FloatArray:
    """Remove the solver's residual infeasibility (eigenvalues ~ -rtol) where the
    projection onto the PSD cone stays in the structure (full or diagonal)."""
    Q, R = structure.split(theta)
    k_q = structure.Q.n_parameters
    theta = theta.copy()
    if structure.Q.psd_projection_keeps_structure:
        theta[:, :k_q] = structure.Q.parameters(project_psd(Q))
    if structure.R.psd_projection_keeps_structure:
        theta[:, k_q:] = structure.R.parameters(project_psd(R))
    return theta


def solve_cm(
    design: CMDesign,
    autocovariance: FloatArray,
    constraint: Constraint,
    options: dict[str, Any],
    *,
    n_samples: int,
    burn_in: int,
    scale2: float = 1.0,
) -> CMEstimate:
    """Solve the (constrained) least squares for one or many autocovariance stacks.

    ``autocovariance`` may be in scaled units (data divided by ``sqrt(scale2)``,
    a power of two): the problem is solved there and the results multiplied
    back, so solvers never see numbers near the ends of float64. Large or tiny
    given autocovariances are scaled the same way.
    """
    _check_constraint(constraint)
    single = autocovariance.ndim == 3
    C = autocovariance[None] if single else autocovariance
    extra = data_scale(np.sqrt(np.abs(C)))  # given autocovariances near the ends of float64
    if extra != 1.0:
        C, scale2 = C / extra**2, scale2 * extra**2
    original, design = design, _scaled_design(design, 1.0 / scale2)
    n_runs = C.shape[0]
    rhs = (C - design.offset).reshape(n_runs, -1)
    A = design.matrix
    col = np.linalg.norm(A, axis=0)
    q_fac, r_fac = np.linalg.qr(A / col)
    theta_u = scipy.linalg.solve_triangular(r_fac, q_fac.T @ rhs.T).T / col
    structure = design.structure
    Q_u, R_u = structure.split(theta_u)
    mins = np.stack([min_eigenvalues(Q_u), min_eigenvalues(R_u)], axis=-1)
    scale = np.stack(
        [np.abs(Q_u).max(axis=(-1, -2), initial=0.0), np.abs(R_u).max(axis=(-1, -2), initial=0.0)],
        axis=-1,
    )
    indefinite = np.any(mins < -1e-12 * np.maximum(scale, 1e-300), axis=-1)
    theta = theta_u.copy()
    converged = np.ones(n_runs, dtype=bool)
    if constraint == "psd" and np.any(indefinite):
        sol = psd_constrained_lstsq(A, rhs[indefinite], structure, theta_start=theta_u[indefinite])
        theta[indefinite] = _snap_to_cone(sol.theta, structure)
        converged[indefinite] = sol.converged
        if not np.all(sol.converged):
            warn(
                f"the PSD-constrained least squares did not converge in "
                f"{int(np.count_nonzero(~sol.converged))} of {n_runs} run(s) after "
                f"{sol.iterations} iterations; see result.converged.",
                ConvergenceWarning,
            )
    elif constraint == "none" and np.any(indefinite):
        warn(
            f"the unconstrained estimate is indefinite in {int(np.count_nonzero(indefinite))} of "
            f"{n_runs} run(s) (smallest eigenvalues Q {mins[:, 0].min():.3g}, R "
            f"{mins[:, 1].min():.3g}); use constraint='psd' for covariances a filter can use.",
            IndefiniteEstimateWarning,
        )
    Q, R = structure.split(theta)
    fitted = (theta @ A.T).reshape(C.shape) + design.offset
    active = indefinite if constraint == "psd" else np.zeros(n_runs, dtype=bool)
    n_used = n_samples - burn_in
    covariance, notes = _parameter_covariance(design, theta, n_used)
    se = np.sqrt(np.maximum(np.diagonal(covariance, axis1=-2, axis2=-1), 0.0))
    zero_counts = _boundary_counts(structure, Q, R, se) * active[:, None]
    on_boundary = np.any(zero_counts > 0, axis=1)
    warn_boundary(on_boundary, zero_counts, _se_text(structure, se * scale2, on_boundary))
    boundary_params = _boundary_parameters(structure, theta, on_boundary)
    relative = relative_standard_errors(structure, theta, se)
    warn_short_log(structure.names, relative, boundary_params, n_used)

    def pick(
        array: np.ndarray[Any, np.dtype[Any]], power: int = 0
    ) -> np.ndarray[Any, np.dtype[Any]]:
        """One run (or all) in the caller's units: ``power`` factors of scale2."""
        out = array
        for _ in range(power):
            out = out * scale2
        return out[0] if single else out

    with np.errstate(over="ignore"):
        overflow = not np.all(np.isfinite(covariance * scale2 * scale2))
    if overflow and np.all(np.isfinite(covariance)):  # parameter variances beyond float64
        covariance = np.full_like(covariance, np.nan)
        notes += (
            "standard errors are not available: the parameter covariance at this scale of the "
            "data is beyond float64 (rescale the data's units)",
        )

    return CMEstimate(
        Q=pick(Q, 1),
        R=pick(R, 1),
        method="cm",
        variant=str(options.get("gain", "given filter gain")),
        options=options,
        parameter_names=structure.names,
        theta=pick(theta, 1),
        n_samples=n_samples,
        entry_names=structure.names,
        entries=pick(theta, 1),
        parameter_covariance=pick(covariance, 2),
        on_boundary=pick(on_boundary),
        notes=notes,
        Q_unconstrained=pick(Q_u, 1),
        R_unconstrained=pick(R_u, 1),
        min_eigenvalues=pick(mins, 1),
        constraint_active=pick(active),
        converged=pick(converged),
        n_used=n_used,
        burn_in=burn_in,
        n_lags=design.n_lags,
        filter_gain=design.filter_gain,
        sample_autocovariance=pick(C, 1),
        fitted_autocovariance=pick(fitted, 1),
        identifiability=design.identifiability,
        structure=original.structure,
    )


def _scaled_design(design: CMDesign, factor: float) -> CMDesign:
    """The design for covariances ``factor`` times as large (known offsets scale)."""
    if factor == 1.0:
        return design
    return replace(design, offset=design.offset * factor, structure=design.structure.scaled(factor))


def _parameter_covariance(
    design: CMDesign, theta: FloatArray, n_used: int
) -> tuple[FloatArray, tuple[str, ...]]:
    """Bartlett covariance of every run's parameters, or NaN with a note saying why not."""
    k = theta.shape[1]
    nan = np.full((theta.shape[0], k, k), np.nan)
    if n_used <= 0:
        return nan, ("standard errors need the number of innovations (pass n_used).",)
    closed = closed_loop_matrix(design.model, design.filter_gain)
    tail = burn_in_for(closed, 0, decay=BARTLETT_DECAY, cap=BARTLETT_MAX_TAIL)
    work = bartlett_work(design.n_lags, design.model.n_outputs, tail)
    if work > BARTLETT_MAX_WORK:
        return nan, (
            f"standard errors were not computed ({work:.2g} operations per run for "
            f"{design.model.n_outputs} outputs); call cm_parameter_covariance(model, estimate).",
        )
    cov = bartlett_parameter_covariance(
        design.model,
        design.filter_gain,
        design.n_lags,
        design.matrix,
        design.structure,
        theta,
        n_used,
        tail,
    )
    return cov, ()


def _boundary_counts(
    structure: ResolvedStructure, Q: FloatArray, R: FloatArray, se: FloatArray
) -> FloatArray:
    """Number of zero eigenvalues of Q and of R per run, ``(n_runs, 2)``."""
    k_q = structure.Q.n_parameters
    counts = []
    for matrix, part in ((Q, se[:, :k_q]), (R, se[:, k_q:])):
        scale = np.nanmax(part, axis=1, initial=0.0) if part.size else np.zeros(len(matrix))
        counts.append(boundary_mask(matrix, np.nan_to_num(scale)).sum(axis=-1))
    return np.stack(counts, axis=-1)


def _boundary_parameters(
    structure: ResolvedStructure, theta: FloatArray, on_boundary: FloatArray
) -> np.ndarray[Any, np.dtype[np.bool_]]:
    """Parameters of boundary runs that sit at zero (no relative standard error)."""
    at_zero = np.abs(theta) <= 1e-8 * np.maximum(np.abs(theta).max(axis=1, keepdims=True), 1e-300)
    return np.asarray(at_zero & on_boundary[:, None])


def _se_text(structure: ResolvedStructure, se: FloatArray, on_boundary: FloatArray) -> str:
    """' (standard errors: Q[0,0] 0.1, ...)' of the first boundary run, for the warning."""
    if not np.any(on_boundary):
        return ""
    run = int(np.argmax(on_boundary))
    listed = ", ".join(f"{n} {v:.3g}" for n, v in zip(structure.names, se[run], strict=True))
    return f" (standard errors{' of the first such run' if len(se) > 1 else ''}: {listed})"


def cm_parameter_covariance(model: LinearModel, estimate: CMEstimate) -> FloatArray:
    """Asymptotic covariance of the CM parameters ``theta`` (unconstrained least squares).

    ``Cov(theta) = A^+ Cov(b_hat) A^+T`` with ``Cov(b_hat)`` from Bartlett's
    formula for sample autocovariances of a Gaussian stationary sequence,

        Cov(C_i[a,b], C_j[c,d]) ~ 1/N_d sum_m (C[m+i-j][a,c] C[m][b,d] + C[m+i][a,d] C[m-j][b,c]),

    evaluated at the model autocovariances of the estimate itself (``Q``, ``R``
    of ``estimate``), so no extra data are needed. The square roots of the
    diagonal are the standard errors that :func:`filterpy_noisecov.tune` uses
    to decide when re-estimation has stopped changing anything.

    Parameters
    ----------
    model : LinearModel
        The model the estimate was computed for.
    estimate : CMEstimate
        A single-log estimate (for a batch, pass ``estimate`` of one run).

    Returns
    -------
    (k, k) ndarray

    Examples
    --------
    >>> import numpy as np
    >>> from filterpy_noisecov import LinearModel, simulate, estimate_cm, cm_parameter_covariance
    >>> model = LinearModel([[0.9]], [[1.0]])
    >>> est = estimate_cm(model, simulate(model, 0.5, 1.0, 40_100, rng=1), filter_gain=[[0.2]])
    >>> se = np.sqrt(np.diag(cm_parameter_covariance(model, est)))
    >>> (se * np.sqrt(40_100 / 401)).round(2)  # scaled to N = 401; Monte Carlo there: 0.097, 0.121
    array([0.09, 0.12])
    """
    if estimate.batched:
        raise DimensionError(
            "cm_parameter_covariance takes a single-log estimate; loop over the runs of a batch."
        )
    design = cm_design(model, estimate.filter_gain, estimate.n_lags, estimate.structure)
    closed = closed_loop_matrix(model, estimate.filter_gain)
    tail = burn_in_for(closed, 0, decay=BARTLETT_DECAY, cap=BARTLETT_MAX_TAIL)
    theta = np.asarray(estimate.theta)[None]
    cov = bartlett_parameter_covariance(
        model,
        estimate.filter_gain,
        estimate.n_lags,
        design.matrix,
        estimate.structure,
        theta,
        max(estimate.n_used, 1),
        tail,
    )
    return np.asarray(cov[0])
