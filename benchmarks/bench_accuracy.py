"""Accuracy against the physical limit: bias, variance and RMSE versus the Cramér-Rao bound.

Systems: the seed example and a 2-state, 2-output system with full Q and R.
Estimators: CM with a filter gain, CM with K = 0, and 3-OM, all unconstrained
where that applies (bias is the point). The bound is the exact Fisher
information of the Gaussian log (full covariance of z, with the simulation's
own initial conditions) at N = 401, and the Whittle approximation at N = 10^4.
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from filterpy_noisecov import (
    DivergenceWarning,
    IndefiniteEstimateWarning,
    LinearModel,
    NoiseStructure,
    cramer_rao_bound,
    estimate_cm,
    estimate_threeom,
    simulate,
    steady_state_gain,
)
from filterpy_noisecov.examples import seed_example


def exact_fisher(
    model: LinearModel, Q: np.ndarray, R: np.ndarray, n: int, P0: np.ndarray
) -> np.ndarray:
    """Fisher information of full Q and R from z[0..n-1] (x0 mean known, covariance P0)."""
    structure = NoiseStructure().resolve(model.n_noise, model.n_outputs)
    F, H, G = model.F, model.H, model.G
    nx, p = model.n_states, model.n_outputs
    powers = np.empty((n, nx, nx))
    powers[0] = np.eye(nx)
    for m in range(1, n):
        powers[m] = F @ powers[m - 1]
    lag = np.subtract.outer(np.arange(n), np.arange(n))  # k - l

    def z_cov(state_cov: np.ndarray, meas: np.ndarray) -> np.ndarray:
        # Sigma[k, l] = H F^(k-l) P_l H^T for k >= l (P_l the state covariance at l)
        lower = np.einsum("an,klnm,lmb->klab", H, powers[np.maximum(lag, 0)], state_cov @ H.T)
        full = np.where(
            (lag >= 0)[:, :, None, None], lower, np.swapaxes(lower, 0, 1).swapaxes(2, 3)
        )
        full = full + np.eye(n)[:, :, None, None] * meas
        return full.transpose(0, 2, 1, 3).reshape(n * p, n * p)

    def state_covs(source: np.ndarray, start: np.ndarray) -> np.ndarray:
        out = np.empty((n, nx, nx))
        out[0] = start
        for k in range(1, n):
            out[k] = F @ out[k - 1] @ F.T + source
        return out

    Sigma = z_cov(state_covs(G @ Q @ G.T, P0), R)
    derivs = [
        z_cov(state_covs(G @ E @ G.T, np.zeros((nx, nx))), np.zeros((p, p)))
        for E in structure.Q.basis
    ]
    derivs += [np.kron(np.eye(n), E) for E in structure.R.basis]
    inv = np.linalg.inv(Sigma)
    T = [inv @ d for d in derivs]
    return np.array([[0.5 * np.trace(a @ b) for b in T] for a in T])


def _systems() -> dict[str, dict[str, Any]]:
    ex = seed_example()
    two = LinearModel([[0.8, 0.3], [-0.2, 0.6]], [[1.0, 0.0], [0.5, 1.0]])
    return {
        "seed (n = 1)": {
            "model": ex.model,
            "Q": ex.Q,
            "R": ex.R,
            "x0": ex.x0,
            "P0": ex.P0,
            "gain": np.array([[0.2]]),
            "Q0": np.array([[1.0]]),
            "R0": np.array([[0.5]]),
        },
        "2-state, 2-output, full Q and R": {
            "model": two,
            "Q": np.array([[0.4, 0.1], [0.1, 0.3]]),
            "R": np.array([[0.5, 0.2], [0.2, 0.8]]),
            "x0": np.zeros(2),
            "P0": np.zeros((2, 2)),
            "gain": steady_state_gain(two, np.eye(2), np.eye(2)).filter_gain,
            "Q0": np.eye(2),
            "R0": np.eye(2),
        },
    }


def _vech(M: np.ndarray) -> np.ndarray:
    rows, cols = [], []
    size = M.shape[-1]
    for j in range(size):
        for i in range(j, size):
            rows.append(i)
            cols.append(j)
    return M[..., rows, cols]


def run(quick: bool = False) -> dict[str, Any]:
    results: dict[str, Any] = {}
    plan = {401: 200, 1000: 20} if quick else {401: 4000, 10_000: 300}
    for name, sysdef in _systems().items():
        model, Q, R = sysdef["model"], sysdef["Q"], sysdef["R"]
        truth = np.concatenate([_vech(Q), _vech(R)])
        per_n = {}
        for n, runs in plan.items():
            z = simulate(model, Q, R, n, x0=sysdef["x0"], P0=sysdef["P0"], n_runs=runs, rng=n)
            if n <= 2000:
                bound = np.diag(np.linalg.inv(exact_fisher(model, Q, R, n, sysdef["P0"])))
                kind = "exact"
            else:
                bound = cramer_rao_bound(model, Q, R, n).variances
                kind = "Whittle"
            rows = {}
            gain, start, Q0, R0 = sysdef["gain"], sysdef["x0"], sysdef["Q0"], sysdef["R0"]
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", IndefiniteEstimateWarning)
                warnings.simplefilter("ignore", DivergenceWarning)
                estimators = {
                    "CM (filter gain)": lambda z=z, m=model, L=gain, x=start: estimate_cm(
                        m, z, filter_gain=L, x0=x, constraint="none"
                    ),
                    "CM (K = 0)": lambda z=z, m=model, L=gain, x=start: estimate_cm(
                        m, z, filter_gain=np.zeros_like(L), x0=x, constraint="none"
                    ),
                    "3-OM": lambda z=z, m=model, q=Q0, r=R0, x=start: estimate_threeom(
                        m, z, Q0=q, R0=r, x0=x, P0=np.eye(m.n_states)
                    ),
                }
                for label, fn in estimators.items():
                    t0 = time.perf_counter()
                    est = fn()
                    seconds = time.perf_counter() - t0
                    theta = np.concatenate(
                        [_vech(np.asarray(est.Q)), _vech(np.asarray(est.R))], axis=1
                    )
                    theta = theta[np.all(np.isfinite(theta), axis=1)]
                    var = theta.var(axis=0, ddof=1)
                    rows[label] = {
                        "bias": (theta.mean(axis=0) - truth).tolist(),
                        "var": var.tolist(),
                        "rmse": np.sqrt(((theta - truth) ** 2).mean(axis=0)).tolist(),
                        "var_over_crlb": (var / bound).tolist(),
                        "seconds": seconds,
                        "runs_used": int(theta.shape[0]),
                    }
            per_n[str(n)] = {
                "n_runs": runs,
                "crlb": bound.tolist(),
                "crlb_kind": kind,
                "rows": rows,
            }
        names = [f"Q{i}{j}" for j in range(Q.shape[0]) for i in range(j, Q.shape[0])]
        names += [f"R{i}{j}" for j in range(R.shape[0]) for i in range(j, R.shape[0])]
        results[name] = {"parameters": names, "truth": truth.tolist(), "by_n": per_n}
    results["rmse_curve"] = _rmse_curve(quick)
    return results


def _rmse_curve(quick: bool) -> dict[str, Any]:
    """Seed example, CM(K = 0.2): RMSE versus N next to the square root of the bound."""
    ex = seed_example()
    sizes = [401, 1000] if quick else [401, 1000, 4000, 10_000, 40_000]
    out = {"n": sizes, "rmse_Q": [], "rmse_R": [], "crlb_sd_Q": [], "crlb_sd_R": []}
    for n in sizes:
        runs = 200 if quick else max(300, 4_000_000 // n)
        z = simulate(
            ex.model, ex.Q, ex.R, n, x0=ex.x0, P0=ex.P0, n_runs=min(runs, 10_000), rng=n + 1
        )
        est = estimate_cm(ex.model, z, filter_gain=[[0.2]], x0=ex.x0, constraint="none")
        out["rmse_Q"].append(float(np.sqrt(((est.Q[:, 0, 0] - 0.5) ** 2).mean())))
        out["rmse_R"].append(float(np.sqrt(((est.R[:, 0, 0] - 1.0) ** 2).mean())))
        bound = cramer_rao_bound(ex.model, ex.Q, ex.R, n).variances
        out["crlb_sd_Q"].append(float(np.sqrt(bound[0])))
        out["crlb_sd_R"].append(float(np.sqrt(bound[1])))
    return out


def figure(result: dict[str, Any], path: Path) -> Path:
    from matplotlib.figure import Figure

    curve = result["rmse_curve"]
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    ax.loglog(curve["n"], curve["rmse_Q"], "o-", label="CM(K = 0.2): RMSE of Q")
    ax.loglog(curve["n"], curve["crlb_sd_Q"], "k--", label="sqrt(CRLB) of Q")
    ax.loglog(curve["n"], curve["rmse_R"], "s-", label="CM(K = 0.2): RMSE of R")
    ax.loglog(curve["n"], curve["crlb_sd_R"], "k:", label="sqrt(CRLB) of R")
    ax.set_xlabel("samples N")
    ax.set_ylabel("error")
    ax.set_title("Seed example: CM error versus the Cramér-Rao bound")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path


def markdown(result: dict[str, Any]) -> str:
    lines = []
    for name, block in result.items():
        if name == "rmse_curve":
            continue
        params = block["parameters"]
        for n, data in block["by_n"].items():
            lines += [
                f"### {name}, N = {n}, {data['n_runs']} runs ({data['crlb_kind']} CRLB)",
                "",
                "| estimator | "
                + " | ".join(f"var/CRLB {p}" for p in params)
                + " | max abs bias | time |",
                "|---|" + "---|" * len(params) + "---|---|",
            ]
            for label, row in data["rows"].items():
                lines.append(
                    f"| {label} | "
                    + " | ".join(f"{v:.2f}" for v in row["var_over_crlb"])
                    + f" | {max(abs(b) for b in row['bias']):.3f} | {row['seconds']:.2f} s |"
                )
            lines.append("")
    curve = result["rmse_curve"]
    lines += [
        "### Seed example, CM(K = 0.2): RMSE versus N",
        "",
        "| N | RMSE Q | sqrt CRLB Q | RMSE R | sqrt CRLB R |",
        "|---|---|---|---|---|",
    ]
    for i, n in enumerate(curve["n"]):
        lines.append(
            "| "
            + " | ".join(
                [str(n)]
                + [f"{curve[key][i]:.4f}" for key in ("rmse_Q", "crlb_sd_Q", "rmse_R", "crlb_sd_R")]
            )
            + " |"
        )
    return "\n".join(lines)
