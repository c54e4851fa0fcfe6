"""Standard errors, boundary directions and the warnings that say what the data cannot support.

Every estimator reports the covariance of its free parameters in the linear
coordinates of the structure (the free entries of ``Q`` and ``R``, or the basis
coefficients), so the same checks apply to all of them:

* **short logs**: a parameter whose standard error exceeds
  :data:`SHORT_LOG_RELATIVE_SE` of its size (a variance: of its value; a
  covariance: of ``sqrt(Q_ii Q_jj)``) is not determined by the data;
* **boundary**: an eigenvalue of ``Q`` or ``R`` at zero (the PSD constraint was
  active) is an answer the data allow but a filter cannot use as it is.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ._linalg import FloatArray, project_psd, symmetric_basis
from ._model import CovarianceStructure, LinearModel, ResolvedStructure
from ._warnings import warn
from .exceptions import BoundaryWarning, ShortLogWarning

__all__ = [
    "BARTLETT_MAX_WORK",
    "BOUNDARY_RTOL",
    "SHORT_LOG_RELATIVE_SE",
    "bartlett_parameter_covariance",
    "boundary_mask",
    "relative_standard_errors",
    "warn_boundary",
    "warn_short_log",
    "weak_directions",
]

#: A parameter whose standard error exceeds this fraction of its size triggers a ShortLogWarning.
SHORT_LOG_RELATIVE_SE = 0.5
#: Eigenvalues below this fraction of the matrix's scale count as zero (the PSD boundary).
BOUNDARY_RTOL = 1e-8
#: Above this many multiply-adds per run, Bartlett's formula is not evaluated eagerly.
BARTLETT_MAX_WORK = 2e8
#: The tail of the innovation autocovariance summed in Bartlett's formula stops below this.
BARTLETT_DECAY = 1e-6
#: ... or after this many lags.
BARTLETT_MAX_TAIL = 2000


def bartlett_work(n_lags: int, n_outputs: int, tail: int) -> float:
    """Multiply-adds per run of :func:`bartlett_parameter_covariance` (for the budget)."""
    return float(n_lags**2 * n_outputs**4 * (2 * tail + 1))


def bartlett_parameter_covariance(
    model: LinearModel,
    filter_gain: FloatArray,
    n_lags: int,
    design: FloatArray,
    structure: ResolvedStructure,
    theta: FloatArray,
    n_used: int,
    tail: int,
) -> FloatArray:
    """Asymptotic covariance of the CM parameters, one ``(k, k)`` matrix per run.

    ``Cov(theta) = A^+ Cov(b_hat) A^+T`` with Bartlett's formula for the
    sample autocovariances of a Gaussian stationary sequence,

        Cov(C_i[a,b], C_j[c,d]) ~ 1/N_d sum_m (C[m+i-j][a,c] C[m][b,d] + C[m+i][a,d] C[m-j][b,c]),

    evaluated at the model autocovariances of each run's own (PSD-projected)
    estimate, for ``|m| <= tail``.

    Parameters
    ----------
    theta : (n_runs, k) array
        Estimates, in the structure's linear coordinates.
    """
    from ._autocovariance import AutocovarianceMap

    g, p = model.n_noise, model.n_outputs
    reach = tail + n_lags
    mapping = AutocovarianceMap(model, filter_gain, reach + 1)
    basis_q, _ = symmetric_basis(g)
    basis_r, _ = symmetric_basis(p)
    C_q, C_r = mapping(basis_q, basis_r)  # autocovariances of each symmetric basis matrix
    Q, R = structure.split(theta)
    vech_q = _vech(project_psd(Q))
    vech_r = _vech(project_psd(R))
    C = np.einsum("ri,ilab->rlab", vech_q, C_q) + np.einsum("ri,ilab->rlab", vech_r, C_r)
    ext = np.concatenate([np.swapaxes(C[:, :0:-1], -1, -2), C], axis=1)  # lags -reach..reach

    def at(offset: int) -> FloatArray:
        start = reach + offset - tail
        return np.asarray(ext[:, start : start + 2 * tail + 1])

    runs = theta.shape[0]
    cov_b = np.empty((runs, n_lags, p * p, n_lags, p * p))
    for i in range(n_lags):
        for j in range(n_lags):
            block = np.einsum("rmac,rmbd->rabcd", at(i - j), at(0)) + np.einsum(
                "rmad,rmbc->rabcd", at(i), at(-j)
            )
            cov_b[:, i, :, j, :] = block.reshape(runs, p * p, p * p)
    cov_b = cov_b.reshape(runs, n_lags * p * p, n_lags * p * p) / max(n_used, 1)
    pinv = np.linalg.pinv(design)
    cov = pinv @ cov_b @ pinv.T
    return np.asarray(0.5 * (cov + np.swapaxes(cov, -1, -2)))


def _vech(matrices: FloatArray) -> FloatArray:
    """Coordinates in :func:`symmetric_basis` (lower triangle, column by column)."""
    size = matrices.shape[-1]
    rows, cols = zip(*[(i, j) for j in range(size) for i in range(j, size)], strict=True)
    return np.asarray(matrices[..., list(rows), list(cols)])


def relative_standard_errors(
    structure: ResolvedStructure, theta: FloatArray, standard_errors: FloatArray
) -> FloatArray:
    """Each standard error over the size of its parameter (``(..., k)``).

    A diagonal entry is measured against its value, an off-diagonal entry
    against ``sqrt(M_ii M_jj)`` (the size of a correlation of one), a basis
    coefficient against its value. Zero sizes give ``inf``.
    """
    Q, R = structure.split(theta)
    sizes = np.concatenate(
        [
            _sizes(structure.Q, theta[..., : structure.Q.n_parameters], Q),
            _sizes(structure.R, theta[..., structure.Q.n_parameters :], R),
        ],
        axis=-1,
    )
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(sizes > 0, standard_errors / np.where(sizes > 0, sizes, 1.0), np.inf)
    return np.asarray(np.where(np.isnan(standard_errors), np.nan, rel))


def _sizes(part: CovarianceStructure, theta: FloatArray, matrix: FloatArray) -> FloatArray:
    sizes = np.abs(theta).astype(float)
    diag = np.sqrt(np.maximum(np.einsum("...ii->...i", matrix), 0.0))
    for index, basis in enumerate(part.basis):
        nonzero = np.argwhere(basis)
        if part.kind != "basis" and len(nonzero) == 2:  # one off-diagonal entry (i, j)
            i, j = nonzero[0]
            sizes[..., index] = diag[..., i] * diag[..., j]
    return sizes


def boundary_mask(matrices: FloatArray, scale: FloatArray) -> FloatArray:
    """Eigenvalues (``(..., m)``, ascending) at the PSD boundary and the eigenvectors.

    Returns a boolean ``(..., m)`` mask of the eigenvalues below
    :data:`BOUNDARY_RTOL` times ``scale`` (per matrix: the larger of its
    largest eigenvalue and the standard errors of its entries).
    """
    eigval = np.linalg.eigvalsh(0.5 * (matrices + np.swapaxes(matrices, -1, -2)))
    top = np.maximum(eigval[..., -1:] if eigval.shape[-1] else 0.0, scale[..., None])
    return np.asarray(eigval <= BOUNDARY_RTOL * top)


#: An eigen-direction of Q within this many standard errors of zero may be raised by a floor.
WEAK_K_SIGMA = 2.0


def weak_directions(
    structure: ResolvedStructure, Q: FloatArray, covariance: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Eigenvectors of ``Q`` whose eigenvalue is within WEAK_K_SIGMA standard errors of zero.

    The eigenvalue ``v^T Q v`` changes with the parameters as ``v^T B_j v``
    (``B_j`` the Q basis matrices), so its standard error follows from the
    parameter covariance of the Q part (delta method). Such a direction is one
    the data cannot tell from zero noise. Returns the ``(g, d)`` orthonormal
    directions and the ``(d,)`` standard errors of Q along them.
    """
    w, v = np.linalg.eigh(0.5 * (Q + Q.T))
    k_q = structure.Q.n_parameters
    if not k_q or not np.all(np.isfinite(covariance[:k_q, :k_q])):
        zero = w <= BOUNDARY_RTOL * max(float(w.max(initial=0.0)), 1e-300)
        return np.asarray(v[:, zero]), np.zeros(int(zero.sum()))
    grad = np.einsum("ai,jab,bi->ij", v, structure.Q.basis, v)  # (g, k_q)
    se = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", grad, covariance[:k_q, :k_q], grad), 0.0))
    weak = w <= WEAK_K_SIGMA * se
    return np.asarray(v[:, weak]), np.asarray(se[weak])


def warn_short_log(
    names: tuple[str, ...],
    relative: FloatArray,
    excluded: np.ndarray[Any, np.dtype[np.bool_]],
    n_samples: int,
) -> None:
    """ShortLogWarning for parameters whose relative standard error is above the limit.

    ``relative`` is ``(n_runs, k)``; ``excluded`` marks parameters that already
    get a BoundaryWarning (an estimate of zero has no relative error).
    """
    bad = (relative > SHORT_LOG_RELATIVE_SE) & ~excluded & np.isfinite(relative)
    if not np.any(bad):
        return
    runs = relative.shape[0]
    worst = np.unravel_index(int(np.argmax(np.where(bad, relative, -np.inf))), bad.shape)
    value = float(relative[worst])
    needed = int(np.ceil(n_samples * (value / SHORT_LOG_RELATIVE_SE) ** 2))
    where = f" in {int(np.count_nonzero(np.any(bad, axis=1)))} of {runs} runs" if runs > 1 else ""
    listed = sorted({names[i] for i in np.nonzero(np.any(bad, axis=0))[0]})
    warn(
        f"the log is too short to determine {', '.join(listed)}{where}: the standard error of "
        f"{names[worst[1]]} is {100 * value:.0f} % of its size (limit "
        f"{100 * SHORT_LOG_RELATIVE_SE:.0f} %); about {needed} samples would bring it to the "
        "limit (standard errors shrink like 1/sqrt(N)), or estimate fewer parameters.",
        ShortLogWarning,
    )


def warn_boundary(
    on_boundary: Any,
    zero_counts: FloatArray,
    standard_errors_text: str,
) -> None:
    """BoundaryWarning: the PSD-constrained answer has zero eigenvalues in some runs.

    ``zero_counts`` is ``(n_runs, 2)``: how many eigenvalues of Q and of R are zero.
    """
    flags = np.atleast_1d(on_boundary)
    if not np.any(flags):
        return
    runs = flags.size
    q_runs = int(np.count_nonzero(zero_counts[:, 0] > 0))
    r_runs = int(np.count_nonzero(zero_counts[:, 1] > 0))
    parts = [f"Q in {q_runs}" if q_runs else "", f"R in {r_runs}" if r_runs else ""]
    where = " and ".join(p for p in parts if p)
    warn(
        f"the PSD-constrained estimate lies on the boundary in {int(flags.sum())} of {runs} "
        f"run(s): a zero eigenvalue of {where} run(s) (see result.on_boundary and "
        f"result.boundary_directions()). The data are consistent with zero there"
        f"{standard_errors_text}; a filter needs R > 0 and a stabilising gain: tune() writes "
        "back a floored copy (see its report).",
        BoundaryWarning,
    )
