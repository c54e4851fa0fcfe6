"""The correlation method's least squares: unconstrained or PSD-constrained, batched over runs."""

from __future__ import annotations

from dataclasses import replace
from typing import Any, Literal, NamedTuple

import numpy as np

from .._batching import Batch
from .._identifiability import ScaledQR
from .._linalg import FloatArray, boundary_mask, project_psd, smallest_eigenvalues
from .._model import LinearModel, ResolvedStructure
from .._psd_lstsq import psd_constrained_lstsq
from .._result import BoolArray, CMEstimate
from .._uncertainty import (
    relative_standard_errors,
    warn_boundary,
    warn_short_log,
)
from .._validation import (
    data_scale,
)
from .._warnings import warn
from ..exceptions import (
    ConvergenceWarning,
    DimensionError,
    IndefiniteEstimateWarning,
    ModelError,
)
from ._bartlett import (
    BARTLETT_MAX_WORK,
    bartlett_parameter_covariance,
    bartlett_work,
)
from ._design import (
    CMDesign,
    cm_design,
)
from ._memo import GainFacts, gain_facts

__all__ = ["Constraint", "check_constraint", "cm_parameter_covariance", "solve_cm"]

Constraint = Literal["psd", "none"]


def check_constraint(constraint: str) -> Constraint:
    if constraint not in ("psd", "none"):
        raise ModelError(f"constraint must be 'psd' or 'none', got {constraint!r}.")
    return constraint  # type: ignore[return-value]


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


def _warn_if_still_indefinite(structure: ResolvedStructure, theta: FloatArray, n_runs: int) -> None:
    """An honest word when no PSD point of the structure was found (none may exist)."""
    smallest, relative = smallest_eigenvalues(*structure.split(theta))
    bad = np.any(relative < -1e-9, axis=-1)
    if np.any(bad):
        warn(
            f"the PSD-constrained estimate is still indefinite in {int(bad.sum())} of {n_runs} "
            f"run(s) (smallest eigenvalues Q {smallest[bad, 0].min():.3g}, R "
            f"{smallest[bad, 1].min():.3g}): no PSD matrix of the structure was found near the "
            "data; check its fixed entries (they may leave no PSD matrix at all).",
            IndefiniteEstimateWarning,
        )


class _Solution(NamedTuple):
    """The least-squares answer of every run, in scaled units."""

    theta: FloatArray
    theta_unconstrained: FloatArray
    unconstrained_matrices: tuple[FloatArray, FloatArray]  # Q and R of theta_unconstrained
    min_eigenvalues: FloatArray
    active: BoolArray
    converged: BoolArray


def solve_cm(
    design: CMDesign,
    autocovariance: FloatArray,
    constraint: Constraint,
    options: dict[str, Any],
    *,
    n_samples: int,
    burn_in: int,
    scale2: float = 1.0,
    facts: GainFacts | None = None,
    sample_covariance: FloatArray | None = None,
) -> CMEstimate:
    """Solve the (constrained) least squares for one or many autocovariance stacks.

    ``autocovariance`` may be in scaled units (data divided by ``sqrt(scale2)``,
    a power of two): the problem is solved there and the results multiplied
    back, so solvers never see numbers near the ends of float64. Large or tiny
    given autocovariances are scaled the same way. ``facts`` are the
    :class:`~filterpy_noisecov.estimators._memo.GainFacts` of the design's model
    and gain, when the caller already has them. ``sample_covariance`` (``(rows, rows)``
    or one per run, in the units of ``autocovariance``) is the covariance of the
    vectorised autocovariances when it is known from the data (gapped logs); without it
    the parameter covariance comes from Bartlett's formula.
    """
    check_constraint(constraint)
    batch = Batch.of(autocovariance, base_ndim=3)
    C = batch.runs
    extra = _autocovariance_scale(C)  # given autocovariances near the ends of float64
    if extra != 1.0:
        C, scale2 = C / extra**2, scale2 * extra**2
    scaled = _scaled_design(design, 1.0 / scale2)
    rhs = (C - scaled.offset).reshape(C.shape[0], -1)
    sol = _least_squares(scaled, rhs, constraint)
    n_used = n_samples - burn_in
    given = None if sample_covariance is None else sample_covariance / extra**4
    structure = scaled.structure
    Q_u, R_u = sol.unconstrained_matrices
    # Without an active constraint the two solutions are one (records copy their arrays).
    Q, R = structure.split(sol.theta) if np.any(sol.active) else (Q_u, R_u)
    covariance, on_boundary, notes = _uncertainty(scaled, sol, (Q, R), n_used, scale2, facts, given)
    fitted = (sol.theta @ scaled.matrix.T).reshape(C.shape) + scaled.offset

    def pick(array: np.ndarray[Any, np.dtype[Any]], power: int = 0) -> Any:
        """One run (or all) in the caller's units: ``power`` factors of scale2."""
        for _ in range(power):
            array = array * scale2
        return batch.pick(array)

    return CMEstimate(
        Q=pick(Q, 1),
        R=pick(R, 1),
        method="cm",
        variant=str(options.get("gain", "given filter gain")),
        options=options,
        parameter_names=structure.names,
        theta=pick(sol.theta, 1),
        n_samples=n_samples,
        entry_names=structure.names,
        entries=pick(sol.theta, 1),
        parameter_covariance=pick(covariance, 2),
        on_boundary=pick(on_boundary),
        notes=notes,
        Q_unconstrained=pick(Q_u, 1),
        R_unconstrained=pick(R_u, 1),
        min_eigenvalues=pick(sol.min_eigenvalues, 1),
        constraint_active=pick(sol.active),
        converged=pick(sol.converged),
        n_used=n_used,
        burn_in=burn_in,
        n_lags=design.n_lags,
        filter_gain=design.filter_gain,
        sample_autocovariance=pick(C, 1),
        fitted_autocovariance=pick(fitted, 1),
        identifiability=design.identifiability,
        structure=design.structure,
    )


def _autocovariance_scale(C: FloatArray) -> float:
    """``data_scale`` of ``sqrt|C|``, whose RMS is ``sqrt(mean |C|)`` (no square roots of
    every entry, no squares that could leave float64)."""
    with np.errstate(over="ignore"):
        mean = float(np.abs(C).mean()) if C.size else 0.0
    if np.isfinite(mean):
        return data_scale(C, float(np.sqrt(mean)))
    return data_scale(np.sqrt(np.abs(C)))


def _least_squares(design: CMDesign, rhs: FloatArray, constraint: Constraint) -> _Solution:
    """Unconstrained solution of every run, then the PSD-constrained one where it is indefinite."""
    A, structure = design.matrix, design.structure
    n_runs = rhs.shape[0]
    factor = design.factor  # the rank test's QR of the same column-scaled matrix
    if factor is None:
        factor = ScaledQR.of(A, np.linalg.norm(A, axis=0))
    theta_u = factor.solve(rhs)
    unconstrained = structure.split(theta_u)
    mins, relative = smallest_eigenvalues(*unconstrained)
    indefinite = np.any(relative < -1e-12, axis=-1)
    theta = theta_u.copy()
    converged = np.ones(n_runs, dtype=bool)
    if constraint == "psd" and np.any(indefinite):
        sol = psd_constrained_lstsq(A, rhs[indefinite], structure, theta_start=theta_u[indefinite])
        theta[indefinite] = _snap_to_cone(sol.theta, structure)
        converged[indefinite] = sol.converged
        _warn_if_still_indefinite(structure, theta[indefinite], n_runs)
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
    active = indefinite if constraint == "psd" else np.zeros(n_runs, dtype=bool)
    return _Solution(theta, theta_u, unconstrained, mins, active, converged)


def _uncertainty(
    design: CMDesign,
    sol: _Solution,
    matrices: tuple[FloatArray, FloatArray],
    n_used: int,
    scale2: float,
    facts: GainFacts | None,
    sample_covariance: FloatArray | None = None,
) -> tuple[FloatArray, BoolArray, tuple[str, ...]]:
    """Parameter covariance, boundary flags and notes; the short-log and boundary warnings
    (``matrices``: ``Q`` and ``R`` of ``sol.theta``)."""
    structure = design.structure
    if sample_covariance is None:
        covariance, notes = _parameter_covariance(design, sol.theta, n_used, facts, matrices)
    else:  # Cov(theta) = A^+ Cov(C_hat) A^+T
        pinv = np.linalg.pinv(design.matrix)
        k = pinv.shape[0]
        covariance = np.broadcast_to(
            pinv @ sample_covariance @ pinv.T, (sol.theta.shape[0], k, k)
        ).copy()
        notes = ("standard errors from batch means of the lag products",)
    se = np.sqrt(np.maximum(np.diagonal(covariance, axis1=-2, axis2=-1), 0.0))
    if np.any(sol.active):  # only constrained runs can sit on the boundary
        zero_counts = _boundary_counts(structure, *matrices, se) * sol.active[:, None]
        on_boundary = np.any(zero_counts > 0, axis=1)
        warn_boundary(on_boundary, zero_counts, _se_text(structure, se * scale2, on_boundary))
        boundary_params = _boundary_parameters(structure, sol.theta, on_boundary)
    else:
        on_boundary = np.zeros(sol.active.shape[0], dtype=bool)
        boundary_params = np.zeros(sol.theta.shape, dtype=bool)
    relative = relative_standard_errors(structure, sol.theta, se, matrices)
    warn_short_log(structure.names, relative, boundary_params, n_used)
    overflow = False
    if scale2 > 1.0:  # only data scaled down can give variances beyond float64
        with np.errstate(over="ignore"):
            overflow = not np.all(np.isfinite(covariance * scale2 * scale2))
    if overflow and np.all(np.isfinite(covariance)):  # parameter variances beyond float64
        covariance = np.full_like(covariance, np.nan)
        notes += (
            "standard errors are not available: the parameter covariance at this scale of the "
            "data is beyond float64 (rescale the data's units)",
        )
    return covariance, on_boundary, notes


def _scaled_design(design: CMDesign, factor: float) -> CMDesign:
    """The design for covariances ``factor`` times as large (known offsets scale)."""
    if factor == 1.0:
        return design
    return replace(design, offset=design.offset * factor, structure=design.structure.scaled(factor))


def _parameter_covariance(
    design: CMDesign,
    theta: FloatArray,
    n_used: int,
    facts: GainFacts | None = None,
    matrices: tuple[FloatArray, FloatArray] | None = None,
) -> tuple[FloatArray, tuple[str, ...]]:
    """Bartlett covariance of every run's parameters, or NaN with a note saying why not
    (``facts``: the design's :class:`GainFacts`, ``matrices``: ``Q`` and ``R`` of
    ``theta``, when the caller has them)."""
    k = theta.shape[1]
    nan = np.full((theta.shape[0], k, k), np.nan)
    if n_used <= 0:
        return nan, ("standard errors need the number of innovations (pass n_used).",)
    if facts is None:
        facts = gain_facts(design.model, design.filter_gain)
    tail = facts.bartlett_tail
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
        basis=facts.bartlett_basis(design.n_lags),
        pinv=facts.pseudo_inverse(design.matrix),
        matrices=matrices,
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
    facts = gain_facts(model, estimate.filter_gain)  # the pieces the estimate itself used
    tail = facts.bartlett_tail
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
        basis=facts.bartlett_basis(estimate.n_lags),
        pinv=facts.pseudo_inverse(design.matrix),
    )
    return np.asarray(cov[0])
