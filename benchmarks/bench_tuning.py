"""Tuned filters on python-control's kinematic-car fusion example: how good is what we write back?

The vehicle of python-control's ``kincar-fusion`` example (3 states, 2 input disturbances,
4 outputs: two position sensors of different quality), discretised at Ts = 0.1. Each run
simulates a log, calls ``estimate_statespace`` (refined CM, PSD-constrained) from the
truth and from guesses 10x off, and scores the written-back predictor gain by the trace of
its steady-state prediction-error covariance against the optimum (``control.dlqe`` with the
true Q, R). Also: the closed-loop spectral radius, the mean NIS after tuning (4 expected),
whether the estimate sat on the PSD boundary, and the warnings raised.
"""

from __future__ import annotations

import time
import warnings
from collections import Counter
from typing import Any

import control
import numpy as np
import scipy.linalg

from filterpy_noisecov import LinearModel, estimate_statespace, simulate, steady_state_gain

TS = 0.1
A = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]])
B = np.array([[0.1, 0.0], [0.0, 0.0], [0.0, 10.0 / 3.0 * TS]])
C = np.vstack([np.eye(2, 3), np.eye(2, 3)])
Q_TRUE = np.diag([0.1, 0.01]) * TS
R_TRUE = np.diag([0.01, 1.0, 1.0, 0.01])


def prediction_error(predictor_gain: np.ndarray) -> float:
    """``tr P`` of the steady-state prediction error of ``x[k+1|k]`` with this gain."""
    closed = A - predictor_gain @ C
    source = B @ Q_TRUE @ B.T + predictor_gain @ R_TRUE @ predictor_gain.T
    return float(np.trace(scipy.linalg.solve_discrete_lyapunov(closed, source)))


def run(quick: bool = False) -> dict[str, Any]:
    truth = LinearModel(A, C, G=B)
    system = control.ss(A, B, C, 0, dt=TS)
    optimum = prediction_error(steady_state_gain(truth, Q_TRUE, R_TRUE).predictor_gain)
    n_samples = 5000 if quick else 50_000
    seeds = range(2 if quick else 12)
    starts = {"truth": (Q_TRUE, R_TRUE), "guesses 10x": (10 * Q_TRUE, R_TRUE / 10)}
    rows = []
    for seed in seeds:
        z = simulate(truth, Q_TRUE, R_TRUE, n_samples, rng=seed)
        for start, (Q0, R0) in starts.items():
            t0 = time.perf_counter()
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                est = estimate_statespace(system, z, Q0=Q0, R0=R0)
            gain = est.predictor_gain
            rows.append(
                {
                    "seed": seed,
                    "start": start,
                    "seconds": time.perf_counter() - t0,
                    "ratio_to_optimum": prediction_error(gain) / optimum,
                    "spectral_radius": float(np.abs(np.linalg.eigvals(A - gain @ C)).max()),
                    "nis_after": est.report.after.nis_mean,
                    "on_boundary": bool(est.estimate.on_boundary),
                    "adjusted": bool(est.report.adjustments),
                    "warnings": sorted({w.category.__name__ for w in caught}),
                }
            )
    return {"n_samples": n_samples, "optimum_trace": optimum, "runs": rows}


def markdown(result: dict[str, Any]) -> str:
    rows = result["runs"]
    lines = [
        f"### kincar fusion, N = {result['n_samples']}: tuned filter versus the dlqe optimum",
        "",
        "| start | runs | worst ratio | median ratio | max rho | mean NIS (4 expected) "
        "| on boundary | adjusted | warnings |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for start in dict.fromkeys(r["start"] for r in rows):
        group = [r for r in rows if r["start"] == start]
        ratios = [r["ratio_to_optimum"] for r in group]
        nis = [r["nis_after"] for r in group if r["nis_after"] is not None]
        counted = Counter(w for r in group for w in r["warnings"])
        named = ", ".join(f"{k} {v}" for k, v in sorted(counted.items())) or "none"
        lines.append(
            f"| {start} | {len(group)} | {max(ratios):.3f} | {np.median(ratios):.3f} | "
            f"{max(r['spectral_radius'] for r in group):.4f} | "
            f"{min(nis):.2f} .. {max(nis):.2f} | {sum(r['on_boundary'] for r in group)} | "
            f"{sum(r['adjusted'] for r in group)} | {named} |"
        )
    return "\n".join(lines)
