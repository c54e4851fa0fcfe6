"""Batched log-barrier method for the PSD-constrained least squares, in reduced form.

Solves, for every right-hand side ``b_r`` at once::

    min_phi 1/2 ||A phi - b_r||^2   s.t.  M_j(phi) = offset_j + sum_i phi_i E_ji >= 0

(one cone block ``M_j`` per structure with free parameters, ``phi`` the column-scaled
parameters) by Newton steps on ``1/2 ||A phi - b||^2 - mu sum_j log det M_j(phi)`` along
the central path ``mu -> 0`` until the duality gap ``mu sum_j m_j`` is below 1e-13 of
the data (the method of :mod:`filterpy_noisecov._psd_lstsq` for one run, here for all).

The Newton matrix is ``G + mu H`` with ``G = A^T A`` formed once and shared by every run
and ``H_il = tr(E_i M^-1 E_l M^-1)``; for bases of unit entries (full, diagonal, known
entries) ``H`` is gathered in closed form, so a step costs ``O(k^2)`` plus one ``k x k``
Cholesky instead of ``O(rows k^2)``. Small problems are stacked over runs (no Python
loop over runs). Gradients and objective values use ``A`` itself, not ``G``, so the
minimiser has the accuracy of an orthogonal-factor solve although the Newton matrices
use the normal equations.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import scipy.linalg

from ._linalg import FloatArray, inverse_and_logdet
from ._threads import one_blas_thread

__all__ = ["BarrierResult", "ConeBlock", "barrier_solve", "cone_blocks", "unit_pairs"]

IntArray = np.ndarray[Any, np.dtype[np.intp]]
BoolArray = np.ndarray[Any, np.dtype[np.bool_]]

#: Stacked inverses for Newton systems up to this size; one Cholesky per run above it.
STACKED_MAX_PARAMETERS = 100


@dataclass(frozen=True, eq=False)
class ConeBlock:
    """One PSD block ``M(phi) = offset + sum_i phi_i basis_i`` over ``phi[sl]``.

    ``rows``/``cols`` are set when every basis matrix is a single symmetric unit pair
    ``e_a e_b^T + e_b e_a^T`` (or ``e_a e_a^T``), scaled by ``1 / scale_i``; then the maps
    and the Newton matrix are index gathers.
    """

    basis: FloatArray  # (k_b, m, m), already divided by the column scales
    offset: FloatArray  # (m, m)
    sl: slice
    rows: IntArray | None
    cols: IntArray | None
    inv_scale: FloatArray  # (k_b,)

    @property
    def size(self) -> int:
        return int(self.offset.shape[0])

    @property
    def diagonal(self) -> bool:
        """Every basis matrix and the offset diagonal: the cone is ``diag(M) >= 0``."""
        offset_diagonal = not np.any(self.offset - np.diag(np.diag(self.offset)))
        return self.rows is not None and bool(np.all(self.rows == self.cols)) and offset_diagonal

    def inverse_logdet(
        self, M: FloatArray, inverse: bool
    ) -> tuple[FloatArray, FloatArray, BoolArray]:
        """``M^-1`` (if asked), ``log det M`` and whether ``M > 0`` (see
        :func:`_inverse_logdet`); the diagonal of a diagonal block alone."""
        if not self.diagonal:
            return _inverse_logdet(M, inverse)
        d = np.diagonal(M, axis1=1, axis2=2)
        inside = np.all(d > 0, axis=1)
        positive = np.where(inside[:, None], d, 1.0)
        W = np.zeros_like(M)
        W[:, np.arange(self.size), np.arange(self.size)] = 1.0 / positive
        return W, np.sum(np.log(positive), axis=1), inside

    def apply(self, phi: FloatArray) -> FloatArray:
        """``M(phi)`` for ``phi`` of shape ``(n, k)`` (the block's slice is taken here)."""
        part = phi[:, self.sl]
        if self.rows is None or self.cols is None:
            return np.asarray(self.offset + np.tensordot(part, self.basis, axes=(1, 0)))
        out = np.zeros((phi.shape[0], self.size, self.size))
        value = part * self.inv_scale
        out[:, self.rows, self.cols] = value
        out[:, self.cols, self.rows] = value
        return np.asarray(out + self.offset)

    def adjoint(self, S: FloatArray) -> FloatArray:
        """``(<E_i, S>)_i`` for a stack ``(n, m, m)`` (``S`` need not be symmetric)."""
        if self.rows is None or self.cols is None:
            return np.asarray(np.tensordot(S, self.basis, axes=([1, 2], [1, 2])))
        both = S[:, self.rows, self.cols] + S[:, self.cols, self.rows]
        half = np.where(self.rows == self.cols, 0.5, 1.0)
        return np.asarray(both * (half * self.inv_scale))

    def schur(self, W: FloatArray) -> FloatArray:
        """``H_il = tr(E_i W E_l W)`` for a stack of symmetric ``W``, ``(n, k_b, k_b)``."""
        if self.rows is None or self.cols is None:
            Y = np.einsum("rab,ibc,rcd->rida", W, self.basis, W, optimize=True)
            H = np.einsum("iad,rlda->ril", self.basis, Y, optimize=True)
            return np.asarray(0.5 * (H + np.swapaxes(H, 1, 2)))
        # E_i = e_a e_b^T + e_b e_a^T: tr(E_i W E_l W) = 2 (W_bc W_ad + W_bd W_ac), l = (c, d);
        # np.take gathers several times faster than fancy indexing here.
        a, b = self.rows, self.cols
        Wa, Wb = np.take(W, a, axis=1), np.take(W, b, axis=1)
        H = np.take(Wb, a, axis=2) * np.take(Wa, b, axis=2)
        H += np.take(Wb, b, axis=2) * np.take(Wa, a, axis=2)
        w = np.where(a == b, 0.5, 1.0) * self.inv_scale
        return np.asarray(H * (2.0 * w[:, None] * w[None, :]))


def unit_pairs(basis: FloatArray) -> tuple[IntArray, IntArray] | None:
    """Row and column of each basis matrix when each is one symmetric unit pair, else None."""
    rows, cols = [], []
    for E in basis:
        idx = np.argwhere(np.tril(E))
        if len(idx) != 1 or np.count_nonzero(E) != (1 if idx[0, 0] == idx[0, 1] else 2):
            return None
        a, b = int(idx[0, 0]), int(idx[0, 1])
        if E[a, b] != 1.0 or E[b, a] != 1.0:
            return None
        rows.append(a)
        cols.append(b)
    return np.asarray(rows, dtype=np.intp), np.asarray(cols, dtype=np.intp)


def cone_blocks(
    parts: tuple[tuple[FloatArray, FloatArray, slice], ...], scale: FloatArray
) -> tuple[ConeBlock, ...]:
    """The cone blocks of ``(basis, offset, slice)`` parts for column scales ``scale``."""
    blocks = []
    for basis, offset, sl in parts:
        inv_scale = 1.0 / scale[sl]
        pairs = unit_pairs(basis)
        rows, cols = (None, None) if pairs is None else pairs
        scaled = basis * inv_scale[:, None, None]
        blocks.append(ConeBlock(scaled, np.asarray(offset), sl, rows, cols, inv_scale))
    return tuple(blocks)


def _factor(K: FloatArray) -> tuple[Callable[[FloatArray], FloatArray], BoolArray]:
    """A solver for the stacked SPD systems ``K x = r`` and which of them are SPD (the
    others get the identity, so one failing run does not stop the rest)."""
    ok = np.ones(K.shape[0], dtype=bool)
    if K.shape[1] <= STACKED_MAX_PARAMETERS:
        try:
            chol = np.linalg.cholesky(K)
        except np.linalg.LinAlgError:
            ok = np.array([_is_spd(k) for k in K], dtype=bool)
            K = np.where(ok[:, None, None], K, np.eye(K.shape[1]))
            chol = np.linalg.cholesky(K)
        del chol  # only the test of definiteness: one stacked LU solve is faster here
        return lambda r: _stacked_solve(K, r), ok
    factors = []
    with one_blas_thread():  # threaded Cholesky at k ~ 2000: 2.5 s against 0.4 s on one
        for run, k in enumerate(K):
            try:
                factors.append(scipy.linalg.cho_factor(k, check_finite=False))
            except (np.linalg.LinAlgError, scipy.linalg.LinAlgError, ValueError):
                ok[run] = False
                factors.append((np.eye(len(k)), False))
    return lambda r: np.stack(
        [scipy.linalg.cho_solve(f, x, check_finite=False) for f, x in zip(factors, r, strict=True)]
    ), ok


def _stacked_solve(K: FloatArray, r: FloatArray) -> FloatArray:
    """``K^-1 r`` run by run; a system that is singular in floating point (entries near the
    ends of float64 at tiny ``mu``) gives a zero step, which stops that run's Newton loop."""
    try:
        return np.asarray(np.linalg.solve(K, r[:, :, None])[:, :, 0])
    except np.linalg.LinAlgError:
        out = np.zeros_like(r)
        for run, (k, x) in enumerate(zip(K, r, strict=True)):
            try:
                out[run] = np.linalg.solve(k, x)
            except np.linalg.LinAlgError:
                pass
        return out


def _is_spd(K: FloatArray) -> bool:
    try:
        np.linalg.cholesky(K)
    except np.linalg.LinAlgError:
        return False
    return bool(np.all(np.isfinite(K)))


def _inverse_logdet(M: FloatArray, inverse: bool) -> tuple[FloatArray, FloatArray, BoolArray]:
    """``M^-1`` (if asked), ``log det M`` and whether ``M > 0``, for a stack ``(n, m, m)``.

    Closed forms for 1 x 1 and 2 x 2 (LAPACK's per-matrix overhead dominates batches of
    small blocks); eigenvalues otherwise.
    """
    if M.shape[-1] <= 2:
        inv, logdet, sign = inverse_and_logdet(M)
        return inv, logdet, np.asarray((sign > 0) & (M[:, 0, 0] > 0))
    if not inverse:
        values = np.linalg.eigvalsh(M)
        inside = np.all(values > 0, axis=1)
        return M, np.sum(np.log(np.where(inside[:, None], values, 1.0)), axis=1), inside
    values, vectors = np.linalg.eigh(M)
    inside = np.all(values > 0, axis=1)
    positive = np.where(inside[:, None], values, 1.0)
    W = (vectors * (1.0 / positive)[:, None, :]) @ np.swapaxes(vectors, 1, 2)
    return W, np.sum(np.log(positive), axis=1), inside


class BarrierResult(NamedTuple):
    """Scaled parameters ``phi`` of every run, which runs reached the gap, Newton steps."""

    phi: FloatArray
    converged: BoolArray
    iterations: int


class _Problem(NamedTuple):
    """Data shared by every Newton step: the scaled design, its Gram matrix, the blocks."""

    A: FloatArray
    G: FloatArray
    rhs: FloatArray
    blocks: tuple[ConeBlock, ...]

    def objective(self, phi: FloatArray, mu: FloatArray, runs: IntArray) -> FloatArray:
        """``1/2 ||A phi - b||^2 - mu sum log det M(phi)``, inf outside the cone."""
        r = phi @ self.A.T - self.rhs[runs]
        value = 0.5 * np.sum(r * r, axis=1)
        for blk in self.blocks:
            _, logdet, inside = blk.inverse_logdet(blk.apply(phi), inverse=False)
            value = np.where(inside, value - mu * logdet, np.inf)
        return np.asarray(value)

    def newton_step(
        self, phi: FloatArray, mu: FloatArray, runs: IntArray
    ) -> tuple[FloatArray, FloatArray, BoolArray]:
        """Newton step and decrement of every run, and which runs' systems were SPD."""
        grad = (phi @ self.A.T - self.rhs[runs]) @ self.A
        K = np.repeat(self.G[None], len(runs), axis=0)
        for blk in self.blocks:
            W, _, inside = blk.inverse_logdet(blk.apply(phi), inverse=True)
            W = np.where(inside[:, None, None], W, np.nan)
            grad[:, blk.sl] -= mu[:, None] * blk.adjoint(W)
            K[:, blk.sl, blk.sl] += mu[:, None, None] * blk.schur(W)
        finite = np.all(np.isfinite(K), axis=(1, 2)) & np.all(np.isfinite(grad), axis=1)
        solve, ok = _factor(np.where(finite[:, None, None], K, np.eye(K.shape[1])))
        step = -solve(np.where(finite[:, None], grad, 0.0))
        ok &= finite & np.all(np.isfinite(step), axis=1)
        step = np.where(ok[:, None], step, 0.0)
        return step, np.einsum("ri,ri->r", -np.where(ok[:, None], grad, 0.0), step), ok


def _newton(
    problem: _Problem, phi: FloatArray, mu: FloatArray, final: BoolArray, max_steps: int
) -> int:
    """Minimise the barrier problem of every run for its ``mu`` (damped Newton with
    backtracking, in place); returns the number of steps of the slowest run.

    Runs near their last ``mu`` (``final``: the last five) are minimised to rounding; the
    others only into Newton's quadratic region (decrement ``lambda^2 <= 0.01 mu``: ``f / mu``
    is self-concordant), which is all the next, smaller ``mu`` needs. (Loose centring down
    to the last ``mu`` leaves rounding-level objective changes to steer the last steps.)
    """
    loose = np.where(final, 0.0, 1e-2 * mu)
    runs = np.arange(len(phi))
    steps = 0
    for steps in range(1, max_steps + 1):  # noqa: B007 - the count is returned
        step, decrement, ok = problem.newton_step(phi[runs], mu[runs], runs)
        base = problem.objective(phi[runs], mu[runs], runs)
        going = ok & (decrement > np.maximum(1e-14 * (1.0 + np.abs(base)), loose[runs]))
        runs, step, decrement, base = runs[going], step[going], decrement[going], base[going]
        if not runs.size:
            break
        t = np.ones(len(runs))
        todo = np.arange(len(runs))
        while todo.size:  # halve the step of each run until it decreases enough
            trial = phi[runs[todo]] + t[todo, None] * step[todo]
            value = problem.objective(trial, mu[runs[todo]], runs[todo])
            bad = (value > base[todo] - 0.25 * t[todo] * decrement[todo]) & (t[todo] > 1e-12)
            t[todo[bad]] *= 0.5
            todo = todo[bad]
        phi[runs] += t[:, None] * step
    return steps


def barrier_solve(
    design: FloatArray,
    gram: FloatArray,
    rhs: FloatArray,
    blocks: tuple[ConeBlock, ...],
    phi_start: FloatArray,
    *,
    gap_rtol: float = 1e-13,
    max_outer: int = 60,
) -> BarrierResult:
    """Solve every run's problem (see the module docstring) in column-scaled coordinates.

    Parameters
    ----------
    design : (n_rows, k) array
        Column-scaled design ``A``.
    gram : (k, k) array
        ``A^T A``.
    rhs : (n_runs, n_rows) array
        Right-hand sides.
    blocks : tuple of ConeBlock
        The cone blocks (from :func:`cone_blocks`).
    phi_start : (n_runs, k) array
        Strictly feasible starts (every ``M_j(phi) > 0``).
    gap_rtol : float
        The central path is followed until ``mu sum_j m_j <= gap_rtol (1 + ||b||^2)``.
    max_outer : int
        Limit on the reductions of ``mu`` (by 10 each); runs that reach it are flagged.

    Returns
    -------
    BarrierResult
    """
    cone_dim = sum(blk.size for blk in blocks)
    phi = phi_start.copy()
    r0 = phi @ design.T - rhs
    mu = np.maximum(0.5 * np.sum(r0 * r0, axis=1), 1e-300) / cone_dim
    target = gap_rtol * (1.0 + np.sum(rhs * rhs, axis=1))
    converged = np.zeros(len(phi), dtype=bool)
    live = np.arange(len(phi))
    iterations = 0
    for _ in range(max_outer):
        sub = _Problem(design, gram, rhs[live], blocks)
        part = phi[live]
        close = mu[live] * cone_dim <= 1e4 * target[live]
        iterations += _newton(sub, part, mu[live], close, 50)
        phi[live] = part
        done = mu[live] * cone_dim <= target[live]
        converged[live[done]] = True
        live = live[~done]
        if not live.size:
            break
        mu[live] *= 0.1
    return BarrierResult(phi, converged, iterations)
