"""Bartlett's formula: the asymptotic covariance of the CM parameters from the model's own
autocovariances (the standard errors of the correlation method)."""

from __future__ import annotations

import numpy as np

from .._autocovariance import AutocovarianceMap
from .._linalg import FloatArray, project_psd, symmetric_basis
from .._model import LinearModel, ResolvedStructure

__all__ = [
    "BARTLETT_DECAY",
    "BARTLETT_MAX_TAIL",
    "BARTLETT_MAX_WORK",
    "bartlett_parameter_covariance",
    "bartlett_work",
]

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
    g, p = model.n_noise, model.n_outputs
    reach = tail + n_lags
    mapping = AutocovarianceMap(model, filter_gain, reach + 1)
    Q, R = structure.split(theta)
    Q, R = project_psd(Q), project_psd(R)
    if theta.shape[0] <= (g * (g + 1) + p * (p + 1)) // 2:  # fewer runs than basis matrices
        C_q, C_r = mapping(Q, R)  # the autocovariances of each run's own Q and R
        C = C_q + C_r
    else:  # many runs (Monte Carlo): those of each basis matrix, then combined per run
        basis_q, _ = symmetric_basis(g)
        basis_r, _ = symmetric_basis(p)
        C_q, C_r = mapping(basis_q, basis_r)
        C = np.einsum("ri,ilab->rlab", _vech(Q), C_q) + np.einsum("ri,ilab->rlab", _vech(R), C_r)
    ext = np.concatenate([np.swapaxes(C[:, :0:-1], -1, -2), C], axis=1)  # lags -reach..reach

    def at(offset: int) -> FloatArray:
        start = reach + offset - tail
        return np.asarray(ext[:, start : start + 2 * tail + 1])

    runs = theta.shape[0]
    cov_b = np.empty((runs, n_lags, p * p, n_lags, p * p))
    for i in range(n_lags):
        for j in range(i, n_lags):  # Cov(b_j, b_i) = Cov(b_i, b_j)^T: half the work
            block = np.einsum("rmac,rmbd->rabcd", at(i - j), at(0)) + np.einsum(
                "rmad,rmbc->rabcd", at(i), at(-j)
            )
            cov_b[:, i, :, j, :] = block.reshape(runs, p * p, p * p)
            cov_b[:, j, :, i, :] = np.swapaxes(cov_b[:, i, :, j, :], -1, -2)
    cov_b = cov_b.reshape(runs, n_lags * p * p, n_lags * p * p) / max(n_used, 1)
    pinv = np.linalg.pinv(design)
    cov = pinv @ cov_b @ pinv.T
    return np.asarray(0.5 * (cov + np.swapaxes(cov, -1, -2)))


def _vech(matrices: FloatArray) -> FloatArray:
    """Coordinates in :func:`symmetric_basis` (lower triangle, column by column)."""
    size = matrices.shape[-1]
    rows, cols = zip(*[(i, j) for j in range(size) for i in range(j, size)], strict=True)
    return np.asarray(matrices[..., list(rows), list(cols)])
