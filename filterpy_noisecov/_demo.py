"""Reproduction of the SYSID 2009 table (the ``noisecov demo`` job)."""

from __future__ import annotations

import time
import warnings
from typing import Any

import numpy as np

from ._crlb import cramer_rao_bound
from ._simulate import simulate
from .estimators.cm import estimate_cm
from .examples import PAPER_TABLE, seed_example
from .exceptions import IndefiniteEstimateWarning

#: Filter-form gains of the two CM rows of the paper's table.
CM_ROWS = {"CM(K = 0.2)": 0.2, "CM(K = 0)": 0.0}


def run_seed_experiment(n_runs: int | None = None, rng: int = 2009) -> dict[str, Any]:
    """Run the paper's Monte Carlo experiment for the CM rows.

    Every estimator sees the same simulated logs; estimates are the
    unconstrained least-squares solutions, as in the paper (the count of runs
    with a negative estimate is reported).

    Returns
    -------
    dict
        ``rows`` (per method: means, variances, timing, indefinite count, the
        paper's numbers), ``crlb`` (Whittle bound at N = 401) and the set-up.
    """
    ex = seed_example()
    runs = ex.n_runs if n_runs is None else int(n_runs)
    t0 = time.perf_counter()
    z = simulate(ex.model, ex.Q, ex.R, ex.n_samples, x0=ex.x0, P0=ex.P0, n_runs=runs, rng=rng)
    sim_seconds = time.perf_counter() - t0
    rows: dict[str, Any] = {}
    for name, gain in CM_ROWS.items():
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", IndefiniteEstimateWarning)
            est = estimate_cm(ex.model, z, filter_gain=[[gain]], x0=ex.x0, constraint="none")
        seconds = time.perf_counter() - t0
        q, r = est.Q[:, 0, 0], est.R[:, 0, 0]
        rows[name] = {
            "mean_Q": float(q.mean()),
            "mean_R": float(r.mean()),
            "var_Q": float(q.var(ddof=1)),
            "var_R": float(r.var(ddof=1)),
            "se_mean_Q": float(q.std(ddof=1) / np.sqrt(runs)),
            "se_mean_R": float(r.std(ddof=1) / np.sqrt(runs)),
            "negative_runs": int(np.count_nonzero((q < 0) | (r < 0))),
            "seconds": seconds,
            "burn_in": est.burn_in,
            "n_lags": est.n_lags,
            "paper": dict(PAPER_TABLE[name]),
        }
    bound = cramer_rao_bound(ex.model, ex.Q, ex.R, ex.n_samples)
    return {
        "experiment": "SYSID 2009 seed example",
        "n_runs": runs,
        "n_samples": ex.n_samples,
        "rng": rng,
        "simulation_seconds": sim_seconds,
        "true": {"Q": float(ex.Q[0, 0]), "R": float(ex.R[0, 0])},
        "crlb": {"var_Q": float(bound.variances[0]), "var_R": float(bound.variances[1])},
        "rows": rows,
    }


def format_seed_table(result: dict[str, Any]) -> str:
    """Plain-text table of :func:`run_seed_experiment` next to the paper's numbers."""
    crlb = result["crlb"]
    header = (
        f"{'method':<13} {'E[Q]':>7} {'E[R]':>7} {'var Q':>8} {'var R':>8} "
        f"{'varQ/CRLB':>9} {'varR/CRLB':>9} | {'paper E[Q]':>10} {'E[R]':>5} {'var Q':>6} "
        f"{'var R':>6} | {'time':>7}"
    )
    lines = [
        f"SYSID 2009 seed example: x[k+1] = 0.9 x[k] + w, z = x + v, Q = 0.5, R = 1, "
        f"N = {result['n_samples']}, M = {result['n_runs']} runs (seed {result['rng']})",
        header,
        "-" * len(header),
    ]
    for name, row in result["rows"].items():
        paper = row["paper"]
        lines.append(
            f"{name:<13} {row['mean_Q']:7.3f} {row['mean_R']:7.3f} {row['var_Q']:8.4f} "
            f"{row['var_R']:8.4f} {row['var_Q'] / crlb['var_Q']:9.2f} "
            f"{row['var_R'] / crlb['var_R']:9.2f} | {paper['mean_Q']:10.2f} "
            f"{paper['mean_R']:5.2f} {paper['var_Q']:6.2f} {paper['var_R']:6.2f} | "
            f"{row['seconds']:6.2f}s"
        )
    lines.append(
        f"{'true / CRLB':<13} {result['true']['Q']:7.3f} {result['true']['R']:7.3f} "
        f"{crlb['var_Q']:8.4f} {crlb['var_R']:8.4f}"
    )
    lines.append(
        "Means are of the unconstrained estimates (standard error of a mean "
        f"<= {max(r['se_mean_Q'] for r in result['rows'].values()):.4f}); CRLB: Whittle "
        "approximation at N = 401. The 3-OM rows need the 3-OM estimator (not in this version)."
    )
    return "\n".join(lines)
