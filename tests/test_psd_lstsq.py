"""The PSD-constrained least squares: KKT conditions, an independent reference (a Cholesky
parametrisation minimised by scipy), batches against one run at a time, fixed entries."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize

from filterpy_noisecov._model import CovarianceStructure, ResolvedStructure
from filterpy_noisecov._psd_ipm import cone_blocks
from filterpy_noisecov._psd_lstsq import _barrier_solve, _parts, psd_constrained_lstsq


def _structure(kind_q: str, kind_r: str, g: int, p: int) -> ResolvedStructure:
    return ResolvedStructure(
        getattr(CovarianceStructure, kind_q)(g, "Q"), getattr(CovarianceStructure, kind_r)(p, "R")
    )


def _problem(seed: int, structure: ResolvedStructure, rows: int, n_runs: int, rank_one: bool):
    """Badly scaled random design; truths with a zero eigenvalue when ``rank_one``, so many
    answers lie on the boundary of the cone."""
    rng = np.random.default_rng(seed)
    k = structure.n_parameters
    A = rng.standard_normal((rows, k)) * rng.uniform(0.1, 10.0, k)
    truths = []
    for s in (structure.Q, structure.R):
        v = rng.standard_normal((n_runs, s.size, 1 if rank_one else s.size))
        truths.append(s.parameters(v @ np.swapaxes(v, 1, 2)))
    b = np.concatenate(truths, axis=1) @ A.T + rng.standard_normal((n_runs, rows))
    return A, b, np.linalg.lstsq(A, b.T, rcond=None)[0].T


def _multipliers(structure: ResolvedStructure, A, b, theta):
    """The matrices ``Lambda`` with ``<E_i, Lambda> = grad_i`` (unique for unit bases)."""
    grad = (theta @ A.T - b) @ A
    k_q = structure.Q.n_parameters
    out = []
    for s, g in ((structure.Q, grad[:, :k_q]), (structure.R, grad[:, k_q:])):
        weights = np.where(np.eye(s.size, dtype=bool), 1.0, 0.5)
        out.append(np.einsum("ri,iab->rab", g, s.basis * weights))
    return out


def _assert_kkt(structure: ResolvedStructure, A, b, theta, tol: float = 1e-9) -> None:
    """Primal and dual feasibility and complementarity, relative to the data's scale."""
    scale_dual = np.linalg.norm(b @ A, axis=1)
    matrices = structure.split(theta)
    scale_primal = np.maximum(
        np.abs(np.concatenate([m.reshape(len(b), -1) for m in matrices], 1)).max(1), 1.0
    )
    for M, Lam in zip(matrices, _multipliers(structure, A, b, theta), strict=True):
        assert np.all(np.linalg.eigvalsh(M)[:, 0] >= -tol * scale_primal)
        assert np.all(np.linalg.eigvalsh(Lam)[:, 0] >= -tol * scale_dual)
        gap = np.abs(np.einsum("rab,rab->r", M, Lam))
        assert np.all(gap <= tol * scale_primal * scale_dual)


def _cholesky_reference(structure: ResolvedStructure, A, b_run, theta_start):
    """min over factors L of 1/2 ||A theta(L L^T) - b||^2 (BFGS from a few starts)."""
    sizes = (structure.Q.size, structure.R.size)
    tril = [np.tril_indices(m) for m in sizes]

    def unpack(x):
        Ls, at = [], 0
        for m, idx in zip(sizes, tril, strict=True):
            L = np.zeros((m, m))
            L[idx] = x[at : at + len(idx[0])]
            Ls.append(L)
            at += len(idx[0])
        return Ls

    def fun(x):
        Ls = unpack(x)
        theta = np.concatenate(
            [s.parameters(L @ L.T) for s, L in zip((structure.Q, structure.R), Ls, strict=True)]
        )
        r = A @ theta - b_run
        Lams = _multipliers(structure, A, b_run[None], theta[None])
        grads = [2.0 * (Lam[0] @ L)[idx] for Lam, L, idx in zip(Lams, Ls, tril, strict=True)]
        return 0.5 * r @ r, np.concatenate(grads)

    best = None
    rng = np.random.default_rng(0)
    for attempt in range(2):
        x0 = []
        for s, sl, idx in zip((structure.Q, structure.R), _slices(structure), tril, strict=True):
            M = s.matrix(theta_start[sl])
            w, V = np.linalg.eigh(M)
            L = np.linalg.cholesky(V @ np.diag(np.maximum(w, 0) + 0.1) @ V.T)
            x0.append(L[idx] + (0.1 * rng.standard_normal(len(idx[0])) if attempt else 0.0))
        res = scipy.optimize.minimize(
            fun,
            np.concatenate(x0),
            jac=True,
            method="BFGS",
            options={"gtol": 1e-11, "maxiter": 20_000},
        )
        if best is None or res.fun < best[0]:
            Ls = unpack(res.x)
            theta = np.concatenate(
                [s.parameters(L @ L.T) for s, L in zip((structure.Q, structure.R), Ls, strict=True)]
            )
            best = (res.fun, theta)
    return best


def _slices(structure: ResolvedStructure):
    k_q = structure.Q.n_parameters
    return slice(0, k_q), slice(k_q, None)


def _objective(A, b, theta):
    r = theta @ A.T - b
    return 0.5 * np.sum(r * r, axis=1)


@pytest.mark.parametrize(
    ("kind_q", "kind_r", "g", "p", "rank_one"),
    [
        ("full", "full", 2, 2, True),
        ("full", "full", 3, 2, False),
        ("diagonal", "full", 3, 2, True),
        ("full", "diagonal", 2, 3, True),
    ],
)
def test_batched_solution_meets_kkt_and_the_cholesky_reference(kind_q, kind_r, g, p, rank_one):
    structure = _structure(kind_q, kind_r, g, p)
    A, b, theta_u = _problem(g + 10 * p, structure, 4 * structure.n_parameters, 60, rank_one)
    sol = psd_constrained_lstsq(A, b, structure, theta_start=theta_u)
    assert sol.converged.all()
    _assert_kkt(structure, A, b, sol.theta)
    f = _objective(A, b, sol.theta)
    on_boundary = 0
    for run in range(0, 60, 12):
        f_ref, theta_ref = _cholesky_reference(structure, A, b[run], theta_u[run])
        # never worse than the reference beyond the barrier's duality gap, 1e-13 (1 + ||b||^2)
        assert f[run] <= f_ref + 1e-12 * (1.0 + b[run] @ b[run])
        scale = np.abs(theta_u[run]).max()
        assert np.abs(sol.theta[run] - theta_ref).max() <= 1e-4 * scale
        on_boundary += (
            min(np.linalg.eigvalsh(m).min() for m in structure.split(sol.theta[run])) < 1e-8 * scale
        )
    assert on_boundary > 0  # the cases exercise the boundary, not just the interior


def test_batch_equals_the_one_run_barrier_method():
    """The batched reduced-form path follows the same central path as the per-run barrier
    method (the one used before), to the same duality gap."""
    structure = _structure("full", "full", 2, 2)
    A, b, theta_u = _problem(3, structure, 24, 40, True)
    sol = psd_constrained_lstsq(A, b, structure, theta_start=theta_u)
    for run in range(40):
        one = _barrier_solve(A, b[run], structure, theta_u[run])
        assert one is not None
        scale = np.abs(theta_u[run]).max()
        assert np.abs(sol.theta[run] - one).max() <= 1e-9 * scale


def test_fixed_entries_and_single_runs_agree_with_the_batch():
    Q = CovarianceStructure.known_entries([[np.nan, 0.2], [0.2, np.nan]], "Q")
    structure = ResolvedStructure(Q, CovarianceStructure.full(2, "R"))
    A, b, theta_u = _problem(5, structure, 20, 30, True)
    sol = psd_constrained_lstsq(A, b, structure, theta_start=theta_u)
    assert sol.converged.all()
    for M in structure.split(sol.theta):
        assert np.all(np.linalg.eigvalsh(M)[:, 0] >= -1e-10)
    for run in (0, 7, 19):
        alone = psd_constrained_lstsq(
            A, b[run : run + 1], structure, theta_start=theta_u[run : run + 1]
        )
        assert np.allclose(
            alone.theta[0], sol.theta[run], rtol=0, atol=1e-10 * np.abs(theta_u[run]).max()
        )
        one = _barrier_solve(A, b[run], structure, theta_u[run])
        assert np.abs(sol.theta[run] - one).max() <= 1e-9 * np.abs(theta_u[run]).max()


def test_schur_gather_matches_the_dense_formula():
    structure = _structure("full", "diagonal", 3, 2)
    scale = np.random.default_rng(1).uniform(0.5, 2.0, structure.n_parameters)
    parts = tuple((s.basis, s.offset, sl) for s, sl in _parts(structure))
    W = np.random.default_rng(2).standard_normal((4, 3, 3))
    W = W @ np.swapaxes(W, 1, 2)
    block = cone_blocks(parts, scale)[0]
    assert block.rows is not None
    dense = np.einsum("iab,rbc,lcd,rda->ril", block.basis, W, block.basis, W)
    assert np.allclose(block.schur(W), dense, rtol=1e-13, atol=1e-13)
