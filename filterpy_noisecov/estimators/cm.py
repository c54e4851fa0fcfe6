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

import warnings
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike

from .._autocovariance import AutocovarianceMap, check_lags
from .._innovations import (
    as_initial_state,
    as_inputs,
    check_filter_gain,
    closed_loop_matrix,
    steady_state_gain,
    streamed_autocovariance,
)
from .._linalg import FloatArray, min_eigenvalues, project_psd
from .._model import LinearModel, NoiseStructure, ResolvedStructure
from .._psd_lstsq import psd_constrained_lstsq
from .._result import CMEstimate, IdentifiabilityReport
from .._validation import as_float_array, as_time_series, check_count
from ..exceptions import (
    ConvergenceWarning,
    DataError,
    DimensionError,
    IdentifiabilityError,
    IndefiniteEstimateWarning,
    ModelError,
)

#: Singular values below this fraction of the largest (column-scaled design) count as zero.
DEFAULT_RANK_RTOL = 1e-9
#: Default burn-in: drop innovations until ``||Fbar^b||_2`` has decayed to this ...
BURN_IN_DECAY = 1e-2
#: ... but never more than this fraction of the log.
BURN_IN_MAX_FRACTION = 0.1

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


def burn_in_for(
    closed_loop: FloatArray,
    n_samples: int,
    *,
    decay: float = BURN_IN_DECAY,
    cap: int | None = None,
) -> int:
    """Smallest ``b`` with ``||closed_loop^b||_2 <= decay``, capped at 10 % of ``n_samples``
    (or at ``cap``)."""
    limit = int(BURN_IN_MAX_FRACTION * n_samples) if cap is None else cap
    power = np.eye(closed_loop.shape[0])
    for b in range(limit + 1):
        if np.linalg.norm(power, 2) <= decay:
            return b
        power = power @ closed_loop
    return limit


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


def identifiability_report(
    matrix: FloatArray, names: tuple[str, ...], rtol: float = DEFAULT_RANK_RTOL
) -> IdentifiabilityReport:
    """Rank test of a design matrix on its column-scaled form."""
    k = matrix.shape[1]
    norms = np.linalg.norm(matrix, axis=0)
    scale = np.where(norms > 0, norms, 1.0)
    scaled = np.where(norms > 0, matrix / scale, 0.0)
    # Thin SVD unless there are fewer equations than parameters (then vt must be k x k).
    _, sing, vt = np.linalg.svd(scaled, full_matrices=matrix.shape[0] < k)
    sing_full = np.zeros(k)
    sing_full[: sing.size] = sing
    top = sing_full.max() if k else 0.0
    rank = int(np.count_nonzero(sing_full > rtol * top)) if top > 0 else 0
    cond = float(top / sing_full[-1]) if k and rank == k else float("inf")
    null = vt[rank:].T / scale[:, None]
    if null.size:
        null = null / np.linalg.norm(null, axis=0)
    return IdentifiabilityReport(
        identifiable=rank == k,
        rank=rank,
        n_parameters=k,
        condition_number=cond if k else 1.0,
        singular_values=sing_full,
        parameter_names=names,
        null_space=null,
        rtol=rtol,
    )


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
    C_Q, C_R = mapping(
        np.concatenate([structure.Q.basis, structure.Q.offset[None]]),
        np.concatenate([structure.R.basis, structure.R.offset[None]]),
    )
    matrix = np.concatenate([C_Q[:-1], C_R[:-1]]).reshape(structure.n_parameters, -1).T
    offset = C_Q[-1] + C_R[-1]
    report = identifiability_report(matrix, structure.names, rank_rtol)
    return CMDesign(matrix, offset, structure, filter_gain, n_lags, report)


def _raise_unidentifiable(design: CMDesign, model: LinearModel, rank_rtol: float) -> None:
    report = design.identifiability
    k, n, p = report.n_parameters, model.n_states, model.n_outputs
    directions = "; ".join(report.describe_null_space())
    hints = [
        "a diagonal Q (NoiseStructure(Q='diagonal'))",
        "a noise input matrix G with fewer columns",
        "fixing known entries (a matrix with NaN marking the free ones)",
    ]
    full_lags = n + 1
    if design.n_lags < full_lags:
        more = cm_design(
            model, design.filter_gain, full_lags, design.structure, rank_rtol=rank_rtol
        )
        if more.identifiability.identifiable:
            hints.insert(0, f"more lags (n_lags={full_lags} makes this structure identifiable)")
    bound = n * p + p * (p + 1) // 2
    counting = (
        f" At most n*p + p(p+1)/2 = {bound} parameters are identifiable from z alone; "
        f"this structure has {k}."
        if k > bound
        else ""
    )
    raise IdentifiabilityError(
        f"Q and R are not identifiable with this structure: the design matrix has rank "
        f"{report.rank} for {k} parameters: the autocovariances do not change along "
        f"{directions}.{counting} Fix: estimate fewer parameters with " + ", or ".join(hints) + "."
    )


def resolve_gain(
    model: LinearModel,
    filter_gain: ArrayLike | None,
    Q0: ArrayLike | None,
    R0: ArrayLike | None,
) -> tuple[FloatArray, str]:
    """The innovation filter's gain and how it was chosen."""
    if filter_gain is not None:
        if Q0 is not None or R0 is not None:
            raise ModelError(
                "pass either filter_gain or the initial guesses Q0 and R0, not both: the "
                "guesses only serve to compute a steady-state gain."
            )
        L = check_filter_gain(model, filter_gain)
        return L, "K = 0 predictor" if not np.any(L) else "given filter gain"
    if Q0 is None or R0 is None:
        raise ModelError(
            "the correlation method needs an innovation filter: pass filter_gain (filter form, "
            "e.g. np.zeros((n_states, n_outputs)) for the K = 0 predictor) or both Q0 and R0 "
            "(their steady-state Kalman gain is used)."
        )
    gain = steady_state_gain(model, Q0, R0)
    return check_filter_gain(model, gain.filter_gain), "steady-state gain of Q0, R0"


def _check_rank_rtol(rank_rtol: float) -> float:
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

    Returns
    -------
    CMEstimate

    Raises
    ------
    IdentifiabilityError
        The structure has more free parameters than the data can determine;
        the message names the invisible parameter combinations.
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
    model.require_discrete("the correlation method")
    model.require_time_invariant("the correlation method")
    z = as_time_series(measurements, "measurements", model.n_outputs, channel_name="n_outputs")
    L, gain_source = resolve_gain(model, filter_gain, Q0, R0)
    u = as_inputs(model, inputs, z)
    start = as_initial_state(model, x0, z.shape[:-2])
    lags = default_n_lags(model) if n_lags is None else check_lags(n_lags)
    n_samples = z.shape[-2]
    if burn_in is None:
        burn = burn_in_for(closed_loop_matrix(model, L), n_samples)
    else:
        burn = check_count(burn_in, "burn_in", minimum=0)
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
        "gain": gain_source,
        "n_lags": lags,
        "burn_in": burn,
        "constraint": _check_constraint(constraint),
        "rank_rtol": float(rank_rtol),
        "structure_Q": design.structure.Q.kind,
        "structure_R": design.structure.R.kind,
        "x0_given": x0 is not None,
        "inputs_given": inputs is not None,
    }
    return solve_cm(design, C_hat, constraint, options, n_samples=n_samples, burn_in=burn)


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
    resolved = (NoiseStructure() if structure is None else structure).resolve(
        model.n_noise, model.n_outputs
    )
    if resolved.n_parameters == 0:
        raise ModelError("the structure has no free parameters: every entry of Q and R is fixed.")
    rtol = _check_rank_rtol(rank_rtol)
    design = cm_design(model, filter_gain, n_lags, resolved, rank_rtol=rtol)
    if not design.identifiability.identifiable:
        _raise_unidentifiable(design, model, rtol)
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
) -> CMEstimate:
    """Solve the (constrained) least squares for one or many autocovariance stacks."""
    _check_constraint(constraint)
    single = autocovariance.ndim == 3
    C = autocovariance[None] if single else autocovariance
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
            warnings.warn(
                f"the PSD-constrained least squares did not converge in "
                f"{int(np.count_nonzero(~sol.converged))} of {n_runs} run(s) after "
                f"{sol.iterations} iterations; see result.converged.",
                ConvergenceWarning,
                stacklevel=3,
            )
    elif constraint == "none" and np.any(indefinite):
        warnings.warn(
            f"the unconstrained estimate is indefinite in {int(np.count_nonzero(indefinite))} of "
            f"{n_runs} run(s) (smallest eigenvalues Q {mins[:, 0].min():.3g}, R "
            f"{mins[:, 1].min():.3g}); use constraint='psd' for covariances a filter can use.",
            IndefiniteEstimateWarning,
            stacklevel=3,
        )
    Q, R = structure.split(theta)
    fitted = (theta @ A.T).reshape(C.shape) + design.offset
    active = indefinite if constraint == "psd" else np.zeros(n_runs, dtype=bool)

    def pick(array: np.ndarray[Any, np.dtype[Any]]) -> np.ndarray[Any, np.dtype[Any]]:
        return array[0] if single else array

    return CMEstimate(
        Q=pick(Q),
        R=pick(R),
        method="cm",
        variant="K = 0 predictor" if not np.any(design.filter_gain) else "filter gain",
        options=options,
        parameter_names=structure.names,
        theta=pick(theta),
        Q_unconstrained=pick(Q_u),
        R_unconstrained=pick(R_u),
        min_eigenvalues=pick(mins),
        constraint_active=pick(active),
        converged=pick(converged),
        n_samples=n_samples,
        n_used=n_samples - burn_in,
        burn_in=burn_in,
        n_lags=design.n_lags,
        filter_gain=design.filter_gain,
        sample_autocovariance=pick(C),
        fitted_autocovariance=pick(fitted),
        identifiability=design.identifiability,
        structure=design.structure,
    )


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
    lags = estimate.n_lags
    tail = burn_in_for(closed_loop_matrix(model, estimate.filter_gain), 0, decay=1e-6, cap=2000)
    reach = tail + lags
    mapping = AutocovarianceMap(model, estimate.filter_gain, reach + 1)
    Q = project_psd(np.asarray(estimate.Q))
    R = project_psd(np.asarray(estimate.R))
    C_Q, C_R = mapping(Q[None], R[None])
    C = C_Q[0] + C_R[0]  # lags 0 .. reach
    ext = np.concatenate([np.swapaxes(C[:0:-1], 1, 2), C])  # lags -reach .. reach

    def at(offset: int) -> FloatArray:
        start = reach + offset - tail
        return ext[start : start + 2 * tail + 1]

    p = model.n_outputs
    cov_b = np.empty((lags, p * p, lags, p * p))
    for i in range(lags):
        for j in range(lags):
            block = np.einsum("mac,mbd->abcd", at(i - j), at(0)) + np.einsum(
                "mad,mbc->abcd", at(i), at(-j)
            )
            cov_b[i, :, j, :] = block.reshape(p * p, p * p)
    cov_b = cov_b.reshape(lags * p * p, lags * p * p) / max(estimate.n_used, 1)
    pinv = np.linalg.pinv(design.matrix)
    cov = pinv @ cov_b @ pinv.T
    return np.asarray(0.5 * (cov + cov.T))
