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
    runs, n_basis = theta.shape[0], (g * (g + 1) + p * (p + 1)) // 2
    if runs <= n_basis:  # fewer runs than basis matrices
        C_q, C_r = mapping(Q, R)  # the autocovariances of each run's own Q and R
        ext = _two_sided(C_q + C_r)
        cov_b = _bartlett_sums(ext, ext, n_lags, tail)
    else:  # many runs (Monte Carlo): from the autocovariances of each basis matrix
        basis_q, _ = symmetric_basis(g)
        basis_r, _ = symmetric_basis(p)
        C_q, C_r = mapping(basis_q, basis_r)
        weights = np.concatenate([_vech(Q), _vech(R)], axis=1)  # (runs, n_basis)
        ext = _two_sided(np.concatenate([C_q, C_r], axis=0))
        if n_basis * n_basis < runs:
            # Bartlett's formula is bilinear in C = sum_i w_i C_i: its value for each
            # ordered pair of basis matrices, then one quadratic form per run.
            left, right = np.divmod(np.arange(n_basis * n_basis), n_basis)
            pairs = _bartlett_sums(ext[left], ext[right], n_lags, tail)
            pairs = pairs.reshape(n_basis, n_basis, *pairs.shape[1:])
            cov_b = np.einsum("ri,rj,ijab->rab", weights, weights, pairs)
        else:
            ext = np.einsum("ri,ilab->rlab", weights, ext)
            cov_b = _bartlett_sums(ext, ext, n_lags, tail)
    cov_b = cov_b / max(n_used, 1)
    pinv = np.linalg.pinv(design)
    cov = pinv @ cov_b @ pinv.T
    return np.asarray(0.5 * (cov + np.swapaxes(cov, -1, -2)))


def _two_sided(C: FloatArray) -> FloatArray:
    """``C[-reach], ..., C[reach]`` from ``C[0..reach]`` (``C[-j] = C[j]^T``)."""
    return np.concatenate([np.swapaxes(C[:, :0:-1], -1, -2), C], axis=1)


def _bartlett_sums(X: FloatArray, Y: FloatArray, n_lags: int, tail: int) -> FloatArray:
    """``sum_m (X[m+i-j][a,c] Y[m][b,d] + X[m+i][a,d] Y[m-j][b,c])`` for all lag pairs,
    ``(runs, n_lags p^2, n_lags p^2)``, from two-sided autocovariance stacks.

    With ``X is Y`` (one sequence) the lower half follows from the upper by symmetry.
    """
    runs, p = X.shape[0], X.shape[-1]
    reach = (X.shape[1] - 1) // 2

    def at(stack: FloatArray, offset: int) -> FloatArray:
        start = reach + offset - tail
        return np.asarray(stack[:, start : start + 2 * tail + 1])

    same = X is Y
    out = np.empty((runs, n_lags, p * p, n_lags, p * p))
    for i in range(n_lags):
        for j in range(i if same else 0, n_lags):  # Cov(b_j, b_i) = Cov(b_i, b_j)^T
            block = np.einsum("rmac,rmbd->rabcd", at(X, i - j), at(Y, 0)) + np.einsum(
                "rmad,rmbc->rabcd", at(X, i), at(Y, -j)
            )
            out[:, i, :, j, :] = block.reshape(runs, p * p, p * p)
            if same:
                out[:, j, :, i, :] = np.swapaxes(out[:, i, :, j, :], -1, -2)
    return out.reshape(runs, n_lags * p * p, n_lags * p * p)


def _vech(matrices: FloatArray) -> FloatArray:
    """Coordinates in :func:`symmetric_basis` (lower triangle, column by column)."""
    size = matrices.shape[-1]
    rows, cols = zip(*[(i, j) for j in range(size) for i in range(j, size)], strict=True)
    return np.asarray(matrices[..., list(rows), list(cols)])
