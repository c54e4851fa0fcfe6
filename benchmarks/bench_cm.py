"""Core CM benchmarks: the seed Monte Carlo, one long log, and scaling in n.

Run ``python benchmarks/run.py`` (or this file directly). Every timing is a
wall-clock best of ``repeats`` on this machine; ratios compare against a
baseline run in the same process.
"""

from __future__ import annotations

import time
import tracemalloc
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from filterpy_noisecov import (
    IndefiniteEstimateWarning,
    LinearModel,
    NoiseStructure,
    cramer_rao_bound,
    estimate_cm,
    innovations,
    simulate,
    steady_state_gain,
)
from filterpy_noisecov.examples import PAPER_TABLE, seed_example
from filterpy_noisecov.testing.strategies import build_covariance, build_stable_matrix


def best_time(func: Callable[[], Any], repeats: int) -> tuple[float, Any]:
    """Best wall time of ``repeats`` calls and the last result."""
    best, result = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = func()
        best = min(best, time.perf_counter() - t0)
    return best, result


def peak_memory(func: Callable[[], Any]) -> float:
    """Peak traced allocation (MiB) during one call."""
    tracemalloc.start()
    try:
        func()
        return tracemalloc.get_traced_memory()[1] / 2**20
    finally:
        tracemalloc.stop()


def seed_monte_carlo(n_runs: int, repeats: int) -> dict[str, Any]:
    """(a) The paper's experiment, both CM rows, batched over all runs."""
    ex = seed_example()
    z = simulate(ex.model, ex.Q, ex.R, ex.n_samples, x0=ex.x0, P0=ex.P0, n_runs=n_runs, rng=1)
    bound = cramer_rao_bound(ex.model, ex.Q, ex.R, ex.n_samples).variances
    rows = {}
    for name, gain in (("CM(K = 0.2)", 0.2), ("CM(K = 0)", 0.0)):

        def run(gain: float = gain) -> Any:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", IndefiniteEstimateWarning)
                return estimate_cm(ex.model, z, filter_gain=[[gain]], x0=ex.x0, constraint="none")

        seconds, est = best_time(run, repeats)
        q, r = est.Q[:, 0, 0], est.R[:, 0, 0]
        rows[name] = {
            "seconds": seconds,
            "mean_Q": float(q.mean()),
            "mean_R": float(r.mean()),
            "var_Q": float(q.var(ddof=1)),
            "var_R": float(r.var(ddof=1)),
            "var_Q_over_crlb": float(q.var(ddof=1) / bound[0]),
            "var_R_over_crlb": float(r.var(ddof=1) / bound[1]),
            "paper": dict(PAPER_TABLE[name]),
        }
    return {
        "n_runs": n_runs,
        "n_samples": ex.n_samples,
        "crlb": bound.tolist(),
        "rows": rows,
        "total_seconds": sum(r["seconds"] for r in rows.values()),
    }


def loop_innovations(model: LinearModel, z: np.ndarray, L: np.ndarray) -> np.ndarray:
    """Baseline: the same fixed-gain filter as a per-sample Python loop."""
    Kp = model.F @ L
    x = np.zeros(model.n_states)
    out = np.empty_like(z)
    for k in range(z.shape[0]):
        e = z[k] - model.H @ x
        out[k] = e
        x = model.F @ x + Kp @ e
    return out


def filterpy_innovations(model: LinearModel, z: np.ndarray, L: np.ndarray) -> np.ndarray:
    """Baseline: a filterpy KalmanFilter run with the fixed gain (update_steadystate)."""
    from filterpy.kalman import KalmanFilter

    kf = KalmanFilter(dim_x=model.n_states, dim_z=model.n_outputs)
    kf.F, kf.H, kf.K = model.F.copy(), model.H.copy(), L.copy()
    out = np.empty_like(z)
    for k in range(z.shape[0]):
        kf.update_steadystate(z[k])
        out[k] = kf.y[:, 0]
        kf.predict_steadystate()
    return out


def four_state_model() -> tuple[LinearModel, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(4)
    F = build_stable_matrix(rng, 4, 0.95)
    H = rng.standard_normal((2, 4))
    return LinearModel(F, H), np.diag(rng.uniform(0.1, 1.0, 4)), build_covariance(rng, 2)


def long_log(n_samples: int, repeats: int, loop: bool) -> dict[str, Any]:
    """(b) One log, n = 4, p = 2 (diagonal Q, full R: a full Q is not identifiable
    from two outputs): full CM estimate, and the innovation step vs a loop."""
    model, Q, R = four_state_model()
    z = simulate(model, Q, R, n_samples, rng=2)
    L = steady_state_gain(model, np.eye(4), np.eye(2)).filter_gain
    structure = NoiseStructure(Q="diagonal")

    def run() -> Any:
        return estimate_cm(model, z, filter_gain=L, structure=structure)

    est_seconds, est = best_time(run, repeats)
    inn_seconds, fast = best_time(lambda: innovations(model, z, filter_gain=L), repeats)
    out: dict[str, Any] = {
        "n_states": 4,
        "n_outputs": 2,
        "n_samples": n_samples,
        "estimate_seconds": est_seconds,
        "innovations_seconds": inn_seconds,
        "estimate_peak_mib": peak_memory(run),
        "data_mib": z.nbytes / 2**20,
        "max_abs_error_Q": float(np.abs(est.Q - Q).max()),
        "max_abs_error_R": float(np.abs(est.R - R).max()),
    }
    if loop:
        loop_seconds, slow = best_time(lambda: loop_innovations(model, z, L), 1)
        out["loop_innovations_seconds"] = loop_seconds
        out["loop_over_vectorised"] = loop_seconds / inn_seconds
        out["max_abs_difference_vs_loop"] = float(np.abs(slow - fast).max())
        fp_seconds, fp = best_time(lambda: filterpy_innovations(model, z, L), 1)
        out["filterpy_innovations_seconds"] = fp_seconds
        out["filterpy_over_vectorised"] = fp_seconds / inn_seconds
        out["max_abs_difference_vs_filterpy"] = float(np.abs(fp - fast).max())
    return out


def scaling(sizes: tuple[int, ...], n_samples: int, repeats: int) -> list[dict[str, Any]]:
    """(c) Time and peak memory vs n (p = n / 2, diagonal Q, full R, N samples).

    H has unit-norm rows so that R stays visible next to H P H^T as n grows
    (with raw Gaussian rows H P H^T ~ n P swamps R and the estimate of R is
    pure noise at any practical N).
    """
    rows = []
    for n in sizes:
        p = max(1, n // 2)
        rng = np.random.default_rng(n)
        H = rng.standard_normal((p, n))
        H /= np.linalg.norm(H, axis=1, keepdims=True)
        model = LinearModel(build_stable_matrix(rng, n, 0.9), H)
        Q = np.diag(rng.uniform(0.1, 1.0, n))
        R = build_covariance(rng, p)
        z = simulate(model, Q, R, n_samples, rng=3)
        L = steady_state_gain(model, np.eye(n), np.eye(p)).filter_gain
        structure = NoiseStructure(Q="diagonal")

        def run(
            model: LinearModel = model,
            z: np.ndarray = z,
            L: np.ndarray = L,
            structure: NoiseStructure = structure,
        ) -> Any:
            return estimate_cm(model, z, filter_gain=L, structure=structure)

        seconds, est = best_time(run, repeats)
        inn_seconds, _ = best_time(lambda m=model, z=z, L=L: innovations(m, z, filter_gain=L), 1)
        k = len(est.parameter_names)
        scale = max(np.abs(Q).max(), np.abs(R).max())
        rows.append(
            {
                "n_states": n,
                "n_outputs": p,
                "n_samples": n_samples,
                "n_parameters": k,
                "n_lags": est.n_lags,
                "design_entries": est.n_lags * p * p * k,
                "seconds": seconds,
                "innovations_seconds": inn_seconds,
                "peak_mib": peak_memory(run),
                "data_mib": z.nbytes / 2**20,
                "n4_mib": n**4 * 8 / 2**20,
                "constraint_active": bool(est.constraint_active),
                "max_relative_error": float(
                    max(np.abs(est.Q - Q).max(), np.abs(est.R - R).max()) / scale
                ),
            }
        )
    return rows


def run(quick: bool = False) -> dict[str, Any]:
    """All core CM benchmarks; ``quick`` shrinks every size for a smoke run."""
    return {
        "seed_monte_carlo": seed_monte_carlo(
            n_runs=500 if quick else 10_000, repeats=1 if quick else 3
        ),
        "long_log": long_log(20_000 if quick else 1_000_000, repeats=1 if quick else 3, loop=True),
        "scaling_n": scaling((2, 4) if quick else (2, 8, 32, 64), 5_000 if quick else 100_000, 1),
    }


def markdown(result: dict[str, Any]) -> str:
    """Markdown tables of :func:`run`'s result."""
    seed = result["seed_monte_carlo"]
    lines = [
        f"### Seed example, M = {seed['n_runs']} runs, N = {seed['n_samples']} (batched)",
        "",
        "| method | E[Q] | E[R] | var Q | var R | var Q / CRLB | var R / CRLB "
        "| paper var Q / R | time |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, row in seed["rows"].items():
        lines.append(
            f"| {name} | {row['mean_Q']:.3f} | {row['mean_R']:.3f} | {row['var_Q']:.4f} | "
            f"{row['var_R']:.4f} | {row['var_Q_over_crlb']:.2f} | {row['var_R_over_crlb']:.2f} | "
            f"{row['paper']['var_Q']} / {row['paper']['var_R']} | {row['seconds']:.3f} s |"
        )
    lines.append(f"| CRLB | | | {seed['crlb'][0]:.4f} | {seed['crlb'][1]:.4f} | | | | |")
    log = result["long_log"]
    lines += [
        "",
        f"### One log: n = 4, p = 2, N = {log['n_samples']}",
        "",
        "| step | time | peak memory |",
        "|---|---|---|",
        f"| full CM estimate | {log['estimate_seconds']:.3f} s | "
        f"{log['estimate_peak_mib']:.0f} MiB (data {log['data_mib']:.0f} MiB) |",
        f"| innovations (Schur + lfilter) | {log['innovations_seconds']:.3f} s | |",
    ]
    if "loop_innovations_seconds" in log:
        lines.append(
            f"| innovations, per-sample Python loop | {log['loop_innovations_seconds']:.3f} s | "
            f"ratio {log['loop_over_vectorised']:.0f}x |"
        )
        lines.append(
            f"| innovations, filterpy KalmanFilter loop | "
            f"{log['filterpy_innovations_seconds']:.3f} s | "
            f"ratio {log['filterpy_over_vectorised']:.0f}x |"
        )
    lines += [
        "",
        "### Scaling in n (p = n/2, diagonal Q, full R)",
        "",
        "| n | p | N | parameters | lags | time | innovations | peak memory | data | an n^4 array "
        "| max error / scale | PSD active |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in result["scaling_n"]:
        lines.append(
            f"| {row['n_states']} | {row['n_outputs']} | {row['n_samples']} | "
            f"{row['n_parameters']} | {row['n_lags']} | {row['seconds']:.3f} s | "
            f"{row['innovations_seconds']:.3f} s | {row['peak_mib']:.1f} MiB | "
            f"{row['data_mib']:.1f} MiB | {row['n4_mib']:.1f} MiB | "
            f"{row['max_relative_error']:.3f} | {row['constraint_active']} |"
        )
    return "\n".join(lines)
