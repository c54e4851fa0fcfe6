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

Two faster exact paths come first: when the structures are diagonal (every
parameter a diagonal entry) the cone reduces to bounds and bounded-variable
least squares solves it; otherwise a log-barrier interior-point method (Newton
steps along the central path, duality gap driven to 1e-13 of the data scale)
does, whenever a strictly feasible start exists: all runs at once, in the
reduced form of :mod:`filterpy_noisecov._psd_ipm` (``A^T A`` formed once, so a
Newton step costs ``O(k^2)`` plus one ``k x k`` Cholesky, whatever the number of
rows). ADMM handles problems without an interior (fixed entries making Q
singular) and the rare runs the batched method leaves unconverged (retried one
by one with the barrier method first).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import scipy.linalg
import scipy.optimize

from ._linalg import FloatArray, min_eigenvalues, project_psd
from ._model import CovarianceStructure, ResolvedStructure
from ._psd_ipm import barrier_solve, cone_blocks, unit_pairs

__all__ = ["BARRIER_MAX_PARAMETERS", "ConstrainedSolution", "onto_cone", "psd_constrained_lstsq"]


class ConstrainedSolution(NamedTuple):
    """Solution of the PSD-constrained least squares for a batch of right-hand sides."""

    theta: FloatArray
    converged: np.ndarray[Any, np.dtype[np.bool_]]
    iterations: int


#: Kept for callers of the old interface: the batched barrier method now serves every size
#: (its Newton steps cost O(k^2) plus one k x k Cholesky, not O(rows k^2)).
BARRIER_MAX_PARAMETERS = 60
#: Runs are solved in chunks of at most this many Newton-matrix entries (memory, not speed).
CHUNK_ENTRIES = 4_000_000


def _bounds(structure: ResolvedStructure) -> FloatArray | None:
    """Lower bounds on theta when the PSD constraint is just "diagonal >= 0".

    That is the case when every basis matrix is a single diagonal unit entry and
    the offsets are diagonal (diagonal or scalar structures); ``None`` otherwise.
    """
    lower = []
    for part in (structure.Q, structure.R):
        off = part.offset
        if np.any(off - np.diag(np.diag(off))):
            return None
        for b in part.basis:
            idx = np.argwhere(b)
            if len(idx) != 1 or idx[0, 0] != idx[0, 1] or b[idx[0, 0], idx[0, 1]] != 1.0:
                return None
            lower.append(-off[idx[0, 0], idx[0, 0]])
    return np.asarray(lower)


_Parts = tuple[tuple[CovarianceStructure, slice], ...]
BoolArray = np.ndarray[Any, np.dtype[np.bool_]]


def _parts(structure: ResolvedStructure) -> _Parts:
    """The structures with free parameters and their slices of ``theta``."""
    k_q = structure.Q.n_parameters
    both = ((structure.Q, slice(0, k_q)), (structure.R, slice(k_q, None)))
    return tuple((s, sl) for s, sl in both if s.n_parameters)


@dataclass(frozen=True, eq=False)
class _Barrier:
    """The log-barrier problem of one run in column-scaled coordinates ``phi = theta * scale``."""

    A: FloatArray
    rhs: FloatArray
    scale: FloatArray
    parts: _Parts

    @classmethod
    def of(cls, design: FloatArray, rhs: FloatArray, structure: ResolvedStructure) -> _Barrier:
        parts = _parts(structure)
        scale = np.linalg.norm(design, axis=0)
        return cls(design / scale, rhs, scale, parts)

    def matrices(self, phi: FloatArray) -> list[FloatArray]:
        theta = phi / self.scale
        return [s.matrix(theta[sl]) for s, sl in self.parts]

    def objective(self, phi: FloatArray, mu: float) -> float:
        """``1/2 ||A phi - b||^2 - mu sum log det M_i`` (inf outside the cone)."""
        try:
            chol = [np.linalg.cholesky(m) for m in self.matrices(phi)]
        except np.linalg.LinAlgError:
            return float(np.inf)
        r = self.A @ phi - self.rhs
        logdet = sum(2.0 * np.sum(np.log(np.diag(c))) for c in chol)
        return float(0.5 * r @ r - mu * logdet)

    def start(self, theta_start: FloatArray) -> FloatArray | None:
        """A strictly feasible start (see :func:`_interior`), scaled."""
        theta0 = _interior(self.parts, theta_start)
        return None if theta0 is None else theta0 * self.scale

    def newton(self, phi: FloatArray, mu: float) -> FloatArray:
        """Minimise the barrier problem for one ``mu`` (damped Newton, backtracking)."""
        AtA = self.A.T @ self.A
        for _ in range(50):
            grad = self.A.T @ (self.A @ phi - self.rhs)
            hess = AtA.copy()
            try:  # near the boundary at tiny mu, M or the Newton system can turn singular:
                for (s, sl), M in zip(self.parts, self.matrices(phi), strict=True):
                    T = np.linalg.inv(M) @ (s.basis / self.scale[sl][:, None, None])  # M^-1 E_i
                    grad[sl] -= mu * np.einsum("kaa->k", T)
                    hess[sl, sl] += mu * np.einsum("iab,jba->ij", T, T)
                step = -np.linalg.solve(hess, grad)
            except np.linalg.LinAlgError:  # then phi is as good as it gets
                break
            decrement = float(-grad @ step)
            base = self.objective(phi, mu)
            if decrement <= 1e-14 * (1.0 + abs(base)):
                break
            t = 1.0
            while self.objective(phi + t * step, mu) > base - 0.25 * t * decrement and t > 1e-12:
                t *= 0.5
            phi = phi + t * step
        return phi


def _positive_definite(matrices: list[FloatArray]) -> bool:
    try:
        for m in matrices:
            np.linalg.cholesky(m)
    except np.linalg.LinAlgError:
        return False
    return True


def _interior(parts: _Parts, theta_start: FloatArray) -> FloatArray | None:
    """A point with every ``M(theta)`` positive definite, or ``None`` if none is found.

    First the PSD projection of the start lifted by a small multiple of I (close to the
    optimum when every entry is free); with fixed entries that may leave the cone, so
    then points on the way to a "centre" with zero free off-diagonals and free diagonal
    entries doubled until they dominate the fixed entries. No interior at all (fixed
    entries that make ``M`` singular) gives ``None``.
    """
    near = theta_start.copy()
    levels = []
    for s, sl in parts:
        M = project_psd(s.matrix(theta_start[sl]))
        level = max(float(np.trace(M)) / s.size, s.size * float(np.abs(s.offset).max()), 1e-12)
        near[sl] = s.parameters(M + 1e-3 * level * np.eye(s.size))
        levels.append(level)
    if _positive_definite([s.matrix(near[sl]) for s, sl in parts]):
        return np.asarray(near)
    for doubling in range(64):  # free diagonals grow until they dominate the fixed entries
        centre = theta_start.copy()
        for (s, sl), level in zip(parts, levels, strict=True):
            centre[sl] = s.parameters(s.offset + level * 2.0**doubling * np.eye(s.size))
        for weight in (0.5, 0.1, 0.0):
            theta = weight * near + (1.0 - weight) * centre
            if _positive_definite([s.matrix(theta[sl]) for s, sl in parts]):
                return np.asarray(theta)
    return None


def onto_cone(
    theta: FloatArray, structure: ResolvedStructure, theta_start: FloatArray
) -> tuple[FloatArray, np.ndarray[Any, np.dtype[np.bool_]]]:
    """Move each run's ``theta`` onto the PSD cone, staying inside the structure.

    Along the segment to an interior point (:func:`_interior`; without one, the offset
    ``theta = 0`` when it is PSD), to the last point where every eigenvalue is >= 0
    (bisection). For ADMM's answer the step is of the order of its tolerance; for an
    estimator without a constraint it is the honest PSD answer nearest along that line.
    Returns the moved ``theta`` and which runs moved; a run with neither anchor stays.
    """
    parts = _parts(structure)

    def psd(candidate: FloatArray) -> bool:
        return all(float(min_eigenvalues(s.matrix(candidate[sl]))) >= 0 for s, sl in parts)

    out = theta.copy()
    moved = np.zeros(theta.shape[0], dtype=bool)
    for run in range(theta.shape[0]):
        if psd(theta[run]):
            continue
        anchor = _interior(parts, theta_start[run])
        if anchor is None and psd(np.zeros_like(theta[run])):
            anchor = np.zeros_like(theta[run])
        if anchor is None:
            continue
        low, high = 0.0, 1.0  # psd at low, not at high
        for _ in range(60):
            mid = 0.5 * (low + high)
            low, high = (mid, high) if psd(anchor + mid * (theta[run] - anchor)) else (low, mid)
        out[run] = anchor + low * (theta[run] - anchor)
        moved[run] = True
    return np.asarray(out), moved


def _barrier_solve(
    design: FloatArray, rhs: FloatArray, structure: ResolvedStructure, theta_start: FloatArray
) -> FloatArray | None:
    """One run by a log-barrier interior-point method (Newton steps on the central path).

    Minimises ``1/2 ||A theta - b||^2 - mu (log det Q(theta) + log det R(theta))`` for
    ``mu -> 0``; the duality gap is ``mu (g + p)``. Returns ``None`` when no strictly
    feasible start exists (e.g. fixed entries that make Q singular), so the caller
    can fall back to ADMM.
    """
    problem = _Barrier.of(design, rhs, structure)
    phi = problem.start(theta_start)
    if phi is None:
        return None
    cone_dim = sum(s.size for s, _ in problem.parts)
    r0 = problem.A @ phi - rhs
    mu = max(float(0.5 * r0 @ r0), 1e-300) / cone_dim
    target = 1e-13 * (1.0 + float(rhs @ rhs))
    for _ in range(60):  # outer (mu) iterations along the central path
        phi = problem.newton(phi, mu)
        if mu * cone_dim <= target:
            break
        mu *= 0.1
    return np.asarray(phi / problem.scale)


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
    n_runs = theta_start.shape[0]
    lower = _bounds(structure)
    if lower is not None:
        # Diagonal structures: the cone constraint is a box; bounded least squares is exact.
        theta = np.empty_like(theta_start)
        for r in range(n_runs):
            theta[r] = scipy.optimize.lsq_linear(
                design, rhs[r], bounds=(lower, np.inf), method="bvls", tol=1e-14
            ).x
        return ConstrainedSolution(theta, np.ones(n_runs, dtype=bool), 0)
    return _barrier_runs(design, rhs, structure, theta_start, rtol, max_iter)


def _strict_starts(parts: _Parts, theta_start: FloatArray) -> tuple[FloatArray, BoolArray]:
    """Strictly feasible starts of every run (see :func:`_interior`), and which runs have one.

    The first guess of :func:`_interior` (the PSD projection lifted by ``1e-3`` of its level)
    for all runs at once; the runs where it leaves the cone (fixed entries) one by one.
    """
    near = theta_start.copy()
    inside = np.ones(len(near), dtype=bool)
    for s, sl in parts:
        M = project_psd(s.matrix(theta_start[:, sl]))
        level = np.maximum(np.trace(M, axis1=1, axis2=2) / s.size, s.size * np.abs(s.offset).max())
        near[:, sl] = s.parameters(
            M + 1e-3 * np.maximum(level, 1e-12)[:, None, None] * np.eye(s.size)
        )
        inside &= min_eigenvalues(s.matrix(near[:, sl])) > 0
    for run in np.nonzero(~inside)[0]:
        start = _interior(parts, theta_start[run])
        if start is not None:
            near[run], inside[run] = start, True
    return near, inside


def _coordinates(structure: CovarianceStructure, matrices: FloatArray) -> FloatArray:
    """:meth:`CovarianceStructure.parameters` of a stack of symmetric matrices; the entries
    themselves for bases of unit entries (the least squares over ``k x m^2`` would cost
    more than the whole solve at ``m = 64``)."""
    pairs = unit_pairs(structure.basis)
    if pairs is None:
        return structure.parameters(matrices)
    rows, cols = pairs
    return np.asarray(matrices[:, rows, cols] - structure.offset[rows, cols])


def _barrier_runs(
    design: FloatArray,
    rhs: FloatArray,
    structure: ResolvedStructure,
    theta_start: FloatArray,
    rtol: float,
    max_iter: int,
) -> ConstrainedSolution:
    """Every run by the batched barrier method; ADMM (pulled onto the cone) for the runs
    without a strictly feasible start, the one-run barrier method first for the runs the
    batch left unconverged."""
    n_runs, k = theta_start.shape
    parts = _parts(structure)
    scale = np.linalg.norm(design, axis=0)
    scaled = design / scale
    gram = scaled.T @ scaled
    blocks = cone_blocks(tuple((s.basis, s.offset, sl) for s, sl in parts), scale)
    start, feasible = _strict_starts(parts, theta_start)
    theta, converged = theta_start.copy(), np.zeros(n_runs, dtype=bool)
    runs = np.nonzero(feasible)[0]
    chunk = max(1, CHUNK_ENTRIES // (k * k))
    for first in range(0, len(runs), chunk):
        part = runs[first : first + chunk]
        sol = barrier_solve(scaled, gram, rhs[part], blocks, start[part] * scale)
        theta[part], converged[part] = sol.phi / scale, sol.converged
    for run in np.nonzero(feasible & ~converged)[0]:  # slow but sure, one run at a time
        retry = _barrier_solve(design, rhs[run], structure, theta_start[run])
        if retry is not None:
            theta[run], converged[run] = retry, True
    missing = np.nonzero(~converged)[0]
    if not missing.size:
        return ConstrainedSolution(theta, converged, 0)
    sub = _admm(design, rhs[missing], structure, theta_start[missing], rtol, max_iter)
    theta[missing] = sub.theta
    converged[missing] = sub.converged
    return ConstrainedSolution(theta, converged, sub.iterations)


def _admm(
    design: FloatArray,
    rhs: FloatArray,
    structure: ResolvedStructure,
    theta_start: FloatArray,
    rtol: float,
    max_iter: int,
) -> ConstrainedSolution:
    """ADMM on the splitting Z = (Q(theta), R(theta)) (see the module docstring), its
    answer pulled onto the cone (:func:`onto_cone`)."""
    n_runs, k = theta_start.shape
    scale_cols = np.linalg.norm(design, axis=0)
    scaled = design / scale_cols
    Ra = np.linalg.qr(scaled, mode="r")
    g, p = structure.Q.size, structure.R.size
    k_q = structure.Q.n_parameters
    # Constraint operator: phi (scaled theta) -> [vec Q part; vec R part].
    L = np.zeros((g * g + p * p, k))
    L[: g * g, :k_q] = structure.Q.basis.reshape(k_q, g * g).T
    L[g * g :, k_q:] = structure.R.basis.reshape(k - k_q, p * p).T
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
    # Feasible to rtol only: pulled onto the cone so the answer is PSD, not nearly so.
    theta = onto_cone(phi / scale_cols, structure, theta_start)[0]
    return ConstrainedSolution(theta, converged, iterations)
