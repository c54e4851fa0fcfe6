"""CM side by side with statsmodels MLE and pykalman EM on the same data.

Seed example (n = 1): the paper's M = 10^4 runs of N = 401, and one log of
N = 10^5. pykalman's full runs would take hours, so its totals are
extrapolated from a timed subset, and its iterations to reach 1 % of the MLE
are counted on a shorter log (EM's rate does not depend on N); both are
marked as extrapolated in the output.
"""

from __future__ import annotations

import time
import warnings
from typing import Any

import numpy as np
from peers import pykalman_em, statsmodels_mle

from filterpy_noisecov import IndefiniteEstimateWarning, estimate_cm, simulate
from filterpy_noisecov.examples import seed_example


def _cm(model: Any, z: np.ndarray, gain: float, x0: np.ndarray) -> Any:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IndefiniteEstimateWarning)
        return estimate_cm(model, z, filter_gain=[[gain]], x0=x0, constraint="none")


def _stats(values: np.ndarray, truth: float) -> dict[str, float]:
    return {
        "mean": float(values.mean()),
        "var": float(values.var(ddof=1)) if values.size > 1 else 0.0,
        "rmse": float(np.sqrt(((values - truth) ** 2).mean())),
    }


def run(quick: bool = False) -> dict[str, Any]:
    ex = seed_example()
    F, H = ex.model.F, ex.model.H
    x0, P0 = ex.x0, ex.P0
    runs = 60 if quick else ex.n_runs
    z = simulate(ex.model, ex.Q, ex.R, ex.n_samples, x0=x0, P0=P0, n_runs=runs, rng=3)
    out: dict[str, Any] = {"n_runs": runs, "n_samples": ex.n_samples}
    # --- the paper's experiment ------------------------------------------------------------
    t0 = time.perf_counter()
    cm = _cm(ex.model, z, 0.2, x0)
    cm_seconds = time.perf_counter() - t0
    rows = {
        "CM(K = 0.2)": {
            "seconds_total": cm_seconds,
            "Q": _stats(cm.Q[:, 0, 0], 0.5),
            "R": _stats(cm.R[:, 0, 0], 1.0),
            "extrapolated": False,
        }
    }
    sm_q, sm_r, sm_t = [], [], []
    for r in range(runs):
        q, rr, s = statsmodels_mle(z[r], F, H, x0, P0)
        sm_q.append(q[0, 0])
        sm_r.append(rr[0, 0])
        sm_t.append(s)
    rows["statsmodels MLE"] = {
        "seconds_total": float(np.sum(sm_t)),
        "Q": _stats(np.array(sm_q), 0.5),
        "R": _stats(np.array(sm_r), 1.0),
        "extrapolated": False,
    }
    subset = 3 if quick else 50
    n_iter = 2 if quick else 10  # pykalman's default is 10
    pk_q, pk_r, pk_t = [], [], []
    for r in range(subset):
        q, rr, s = pykalman_em(z[r], F, H, x0, P0, n_iter=n_iter)
        pk_q.append(q[0, 0])
        pk_r.append(rr[0, 0])
        pk_t.append(s)
    rows[f"pykalman EM ({n_iter} iterations)"] = {
        "seconds_total": float(np.mean(pk_t) * runs),
        "Q": _stats(np.array(pk_q), 0.5),
        "R": _stats(np.array(pk_r), 1.0),
        "extrapolated": True,
        "timed_runs": subset,
    }
    out["paper_experiment"] = rows
    out["speedup_vs_statsmodels"] = rows["statsmodels MLE"]["seconds_total"] / cm_seconds
    # --- one long log ----------------------------------------------------------------------
    n_long = 5_000 if quick else 100_000
    z1 = simulate(ex.model, ex.Q, ex.R, n_long, x0=x0, P0=P0, rng=4)
    t0 = time.perf_counter()
    repeats = 5
    for _ in range(repeats):
        cm1 = _cm(ex.model, z1, 0.2, x0)
    cm1_seconds = (time.perf_counter() - t0) / repeats
    sq, sr, ss = statsmodels_mle(z1, F, H, x0, P0)
    per_iter = pykalman_em(z1, F, H, x0, P0, n_iter=1 if quick else 2)[2] / (1 if quick else 2)
    # iterations for EM to get within 1 % of the MLE (counted on a shorter log)
    n_count = 2_000
    zc = z1[:n_count]
    mq, mr, _ = statsmodels_mle(zc, F, H, x0, P0)
    from pykalman import KalmanFilter

    kf = KalmanFilter(
        transition_matrices=F,
        observation_matrices=H,
        transition_covariance=np.eye(1),
        observation_covariance=np.eye(1),
        initial_state_mean=x0,
        initial_state_covariance=P0,
        em_vars=["transition_covariance", "observation_covariance"],
    )
    needed = None
    cap = 20 if quick else 400
    for it in range(1, cap + 1):
        kf = kf.em(zc, n_iter=1)
        close = (
            abs(kf.transition_covariance[0, 0] / mq[0, 0] - 1) < 0.01
            and abs(kf.observation_covariance[0, 0] / mr[0, 0] - 1) < 0.01
        )
        if close:
            needed = it
            break
    out["long_log"] = {
        "n_samples": n_long,
        "cm_seconds": cm1_seconds,
        "cm_Q": float(cm1.Q[0, 0]),
        "cm_R": float(cm1.R[0, 0]),
        "statsmodels_seconds": ss,
        "statsmodels_Q": float(sq[0, 0]),
        "statsmodels_R": float(sr[0, 0]),
        "pykalman_seconds_per_iteration": per_iter,
        "pykalman_iterations_to_1pct_of_mle": needed,
        "pykalman_iterations_cap": cap,
        "pykalman_seconds_to_1pct_extrapolated": None if needed is None else per_iter * needed,
        "speedup_vs_statsmodels": ss / cm1_seconds,
        "speedup_vs_pykalman_converged": None
        if needed is None
        else per_iter * needed / cm1_seconds,
    }
    return out


def markdown(result: dict[str, Any]) -> str:
    rows = result["paper_experiment"]
    lines = [
        f"### Paper's experiment: M = {result['n_runs']} runs of N = {result['n_samples']}, "
        "same data",
        "",
        "| method | E[Q] | var Q | RMSE Q | E[R] | var R | RMSE R | total time |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, row in rows.items():
        note = f" (extrapolated from {row['timed_runs']} runs)" if row["extrapolated"] else ""
        lines.append(
            f"| {name} | {row['Q']['mean']:.3f} | {row['Q']['var']:.4f} | {row['Q']['rmse']:.3f} | "
            f"{row['R']['mean']:.3f} | {row['R']['var']:.4f} | {row['R']['rmse']:.3f} | "
            f"{row['seconds_total']:.2f} s{note} |"
        )
    lines.append("")
    lines.append(
        f"CM is {result['speedup_vs_statsmodels']:.0f}x faster than statsmodels MLE over the "
        "same runs."
    )
    long = result["long_log"]
    needed = long["pykalman_iterations_to_1pct_of_mle"]
    lines += [
        "",
        f"### One log, N = {long['n_samples']}",
        "",
        "| method | Q | R | time |",
        "|---|---|---|---|",
        f"| CM(K = 0.2) | {long['cm_Q']:.4f} | {long['cm_R']:.4f} | "
        f"{long['cm_seconds'] * 1e3:.1f} ms |",
        f"| statsmodels MLE | {long['statsmodels_Q']:.4f} | {long['statsmodels_R']:.4f} | "
        f"{long['statsmodels_seconds']:.2f} s |",
        f"| pykalman EM, one iteration | | | {long['pykalman_seconds_per_iteration']:.2f} s |",
        "| pykalman EM to 1 % of the MLE | | | "
        + (
            f"{needed} iterations: {long['pykalman_seconds_to_1pct_extrapolated']:.0f} s "
            "(extrapolated) |"
            if needed
            else f"not within 1 % after {long['pykalman_iterations_cap']} iterations |"
        ),
        "",
        f"CM is {long['speedup_vs_statsmodels']:.0f}x faster than statsmodels MLE"
        + (
            f" and {long['speedup_vs_pykalman_converged']:.0f}x faster than pykalman EM run to "
            "1 % of the MLE."
            if needed
            else "."
        ),
    ]
    return "\n".join(lines)
