"""The PSD-constrained CM least squares against the unconstrained one, from the design on.

Two cases where the constraint is active: (a) one log of a large model (n = 128 states,
p = 64 outputs, diagonal Q with a quarter of its true variances zero, full R: 2208
parameters) and (b) a batch of 2000 short logs of a 2-state model with full 2 x 2 Q and
R. The design is built first and not timed (it is sped up separately); "unconstrained"
is the orthogonal-factor solve of every run, "constrained" the PSD solve of the runs
whose unconstrained estimate is indefinite (what ``constraint='psd'`` adds). The KKT
residual is the largest of primal infeasibility, dual infeasibility and complementarity,
each relative to the data (the dual variables are the gradient mapped onto Q and R).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import scipy.linalg
from bench_scale import _model

from filterpy_noisecov import LinearModel, NoiseStructure, estimate_cm, simulate, steady_state_gain
from filterpy_noisecov._linalg import smallest_eigenvalues
from filterpy_noisecov._model import ResolvedStructure, resolve_noise_structure
from filterpy_noisecov._psd_lstsq import psd_constrained_lstsq
from filterpy_noisecov.estimators._design import cm_design

__all__ = ["kkt_residual", "markdown", "run"]


def _unconstrained(A: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """The solve of ``estimators._solve._least_squares`` (column-scaled QR)."""
    col = np.linalg.norm(A, axis=0)
    q_fac, r_fac = np.linalg.qr(A / col)
    return np.asarray(scipy.linalg.solve_triangular(r_fac, q_fac.T @ rhs.T).T / col)


def kkt_residual(
    A: np.ndarray,
    rhs: np.ndarray,
    structure: ResolvedStructure,
    theta: np.ndarray,
    theta_start: np.ndarray,
) -> float:
    """Largest relative KKT violation over the runs (bases of unit entries only).

    Primal quantities are relative to the largest entry of the unconstrained ``Q``, ``R``
    (the answer itself may be 0), dual ones to ``||A^T b||``.
    """
    grad = (theta @ A.T - rhs) @ A
    dual_scale = np.linalg.norm(rhs @ A, axis=1)
    primal_scale = np.maximum(
        np.max([np.abs(m).max(axis=(1, 2)) for m in structure.split(theta_start)], axis=0), 1e-300
    )
    k_q = structure.Q.n_parameters
    worst = 0.0
    for s, g, t in (
        (structure.Q, grad[:, :k_q], theta[:, :k_q]),
        (structure.R, grad[:, k_q:], theta[:, k_q:]),
    ):
        M = s.matrix(t)
        Lam = np.einsum("ri,iab->rab", g, s.basis * np.where(np.eye(s.size, dtype=bool), 1.0, 0.5))
        worst = max(
            worst,
            float(np.max(np.maximum(-np.linalg.eigvalsh(M)[:, 0], 0.0) / primal_scale)),
            float(np.max(np.maximum(-np.linalg.eigvalsh(Lam)[:, 0], 0.0) / dual_scale)),
            float(np.max(np.abs(np.einsum("rab,rab->r", M, Lam)) / (primal_scale * dual_scale))),
        )
    return worst


def _case(
    name: str, model: LinearModel, z: np.ndarray, L: np.ndarray, spec: NoiseStructure
) -> dict[str, Any]:
    est = estimate_cm(model, z, filter_gain=L, structure=spec, constraint="none")
    structure = resolve_noise_structure(spec, model.n_noise, model.n_outputs)
    design = cm_design(model, L, est.n_lags, structure)
    C = np.asarray(est.sample_autocovariance).reshape(-1, *design.offset.shape)
    A, rhs = design.matrix, (C - design.offset).reshape(len(C), -1)
    t0 = time.perf_counter()
    theta_u = _unconstrained(A, rhs)
    unconstrained = time.perf_counter() - t0
    _, relative = smallest_eigenvalues(*structure.split(theta_u))
    active = np.any(relative < -1e-12, axis=-1)
    t0 = time.perf_counter()
    sol = psd_constrained_lstsq(A, rhs[active], structure, theta_start=theta_u[active])
    constrained = time.perf_counter() - t0
    return {
        "case": name,
        "n_parameters": structure.n_parameters,
        "n_rows": A.shape[0],
        "n_runs": len(rhs),
        "n_active": int(active.sum()),
        "constrained_seconds": constrained,
        "unconstrained_seconds": unconstrained,
        "ratio": constrained / unconstrained,
        "converged": bool(np.all(sol.converged)),
        "kkt_residual": kkt_residual(A, rhs[active], structure, sol.theta, theta_u[active]),
    }


def run(quick: bool = False) -> dict[str, Any]:
    n, p = (16, 8) if quick else (128, 64)
    model, Q, R = _model(n, p, 5)
    q = np.diag(Q).copy()
    q[: n // 4] = 0.0  # a quarter of the true variances zero: the constraint is active
    L = steady_state_gain(model, np.eye(n), np.eye(p)).filter_gain
    z = simulate(model, np.diag(q), R, 10_000, rng=7)
    large = _case(
        f"n = {n}, p = {p}, diagonal Q, full R, N = 10^4",
        model,
        z,
        L,
        NoiseStructure(Q="diagonal", R="full"),
    )
    small = LinearModel([[0.9, 0.2], [0.0, 0.7]], np.eye(2))
    runs = 200 if quick else 2000
    Q2, R2 = np.array([[0.04, 0.02], [0.02, 0.01]]), np.array([[1.0, 0.3], [0.3, 0.5]])
    L2 = steady_state_gain(small, np.eye(2), np.eye(2)).filter_gain
    z2 = simulate(small, Q2, R2, 200, rng=8, n_runs=runs)
    batch = _case(
        f"{runs} logs, n = 2, full 2x2 Q and R, N = 200",
        small,
        z2,
        L2,
        NoiseStructure(Q="full", R="full"),
    )
    return {"rows": [large, batch]}


def markdown(result: dict[str, Any]) -> str:
    lines = [
        "### PSD-constrained least squares against the unconstrained solve (from the design on)",
        "",
        "| case | parameters | runs (constraint active) | constrained | unconstrained | ratio "
        "| KKT residual |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['case']} | {r['n_parameters']} | {r['n_runs']} ({r['n_active']}) | "
            f"{r['constrained_seconds']:.3f} s | {r['unconstrained_seconds']:.3f} s | "
            f"{r['ratio']:.2f} | {r['kkt_residual']:.1e} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    import sys

    print(markdown(run(quick="--quick" in sys.argv)))
