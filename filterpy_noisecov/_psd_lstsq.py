"""Least squares over affinely parametrised PSD matrices (the constrained CM).

Solves, for each right-hand side ``b_r``::

    min_theta ||A theta - b_r||^2   s.t.  Q(theta) >= 0,  R(theta) >= 0

with ``Q(theta) = Q_offset + sum theta_i Q_i`` (likewise ``R``). The problem is
convex (Rajamani & Rawlings, Automatica 2009). It is solved by ADMM on the
splitting ``Z = (Q(theta), R(theta))``, ``Z`` in the PSD cone: a linear solve
in ``theta`` (one eigendecomposition serves every penalty ``rho``), then an
eigenvalue projection of ``Z``, with per-run residual balancing of ``rho``.
Its fixed points are exactly the KKT points of the problem, so the result is
the constrained optimum, not a clipped unconstrained answer.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import scipy.linalg

from ._linalg import FloatArray, project_psd
from ._model import ResolvedStructure


class ConstrainedSolution(NamedTuple):
    """Solution of the PSD-constrained least squares for a batch of right-hand sides."""

    theta: FloatArray
    converged: np.ndarray[Any, np.dtype[np.bool_]]
    iterations: int


def psd_constrained_lstsq(
    design: FloatArray,
    rhs: FloatArray,
    structure: ResolvedStructure,
    *,
    theta_start: FloatArray,
    rtol: float = 1e-10,
    max_iter: int = 50_000,
) -> ConstrainedSolution:
    """Batched PSD-constrained least squares (see the module docstring).

    Parameters
    ----------
    design : (n_rows, k) array
        Full-column-rank design matrix ``A``.
    rhs : (n_runs, n_rows) array
        Right-hand sides ``b_r`` (known offsets already subtracted).
    structure : ResolvedStructure
        Parametrisation of ``Q`` and ``R``.
    theta_start : (n_runs, k) array
        Warm start (the unconstrained solution).
    rtol : float
        Relative tolerance on the primal and dual residuals.
    max_iter : int
        Iteration limit; runs that hit it are flagged, not hidden.
    """
    n_runs, k = theta_start.shape
    scale_cols = np.linalg.norm(design, axis=0)
    scaled = design / scale_cols
    Ra = np.linalg.qr(scaled, mode="r")
    g, p = structure.Q.size, structure.R.size
    k_q = structure.Q.n_parameters
    # Constraint operator: phi (scaled theta) -> [vec Q part; vec R part].
    L = np.zeros((g * g + p * p, k))
    L[: g * g, :k_q] = structure.Q.basis.reshape(k_q, -1).T
    L[g * g :, k_q:] = structure.R.basis.reshape(k - k_q, -1).T
    L = L / scale_cols
    offset = np.concatenate([structure.Q.offset.ravel(), structure.R.offset.ravel()])
    op_norm = float(np.sqrt(np.linalg.eigvalsh(L.T @ L)[-1])) or 1.0  # ||L||_2, k x k work
    L, offset = L / op_norm, offset / op_norm
    # M(rho) = Ra^T Ra + rho L^T L = Ra^T V (I + rho diag(lam)) V^T Ra; W = Ra^-1 V.
    Ra_inv = scipy.linalg.solve_triangular(Ra, np.eye(k))
    lam, V = np.linalg.eigh(Ra_inv.T @ (L.T @ L) @ Ra_inv)
    W = Ra_inv @ V
    lin = rhs @ scaled  # (n_runs, k): A^T b in scaled coordinates
    rho = np.ones(n_runs)

    def project(values: FloatArray) -> FloatArray:
        q = project_psd(values[:, : g * g].reshape(-1, g, g)).reshape(n_runs, -1)
        r = project_psd(values[:, g * g :].reshape(-1, p, p)).reshape(n_runs, -1)
        return np.concatenate([q, r], axis=1)

    phi = theta_start * scale_cols
    Z = project(phi @ L.T + offset)
    U = np.zeros_like(Z)
    data_scale = np.maximum(np.linalg.norm(Z, axis=1), np.linalg.norm(offset) + 1e-300)
    converged = np.zeros(n_runs, dtype=bool)
    iterations = 0
    for iterations in range(1, max_iter + 1):  # noqa: B007 - the count is returned
        rhs_phi = lin + rho[:, None] * ((Z - U - offset) @ L)
        phi = ((rhs_phi @ W) / (1.0 + rho[:, None] * lam)) @ W.T
        Lphi = phi @ L.T + offset
        Z_old = Z
        Z = project(Lphi + U)
        U = U + Lphi - Z
        primal = np.linalg.norm(Lphi - Z, axis=1)
        dual = rho * np.linalg.norm((Z - Z_old) @ L, axis=1)
        eps_primal = rtol * np.maximum(
            np.maximum(np.linalg.norm(Lphi, axis=1), np.linalg.norm(Z, axis=1)), data_scale
        )
        eps_dual = rtol * np.maximum(
            np.linalg.norm(rho[:, None] * (U @ L), axis=1), np.linalg.norm(lin, axis=1)
        )
        converged = (primal <= eps_primal) & (dual <= eps_dual)
        if np.all(converged):
            break
        # Residual balancing (Boyd et al. 2011, sec. 3.4.1), scaled dual U = Y / rho.
        grow = primal > 10.0 * dual
        shrink = dual > 10.0 * primal
        rho = np.where(grow, 2.0 * rho, np.where(shrink, 0.5 * rho, rho))
        U = np.where(grow[:, None], 0.5 * U, np.where(shrink[:, None], 2.0 * U, U))
    return ConstrainedSolution(phi / scale_cols, converged, iterations)
