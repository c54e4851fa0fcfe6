"""3-OM benchmarks: the seed Monte Carlo (M = 10^4) from both starting points.

Run ``python benchmarks/run.py --only threeom``. The recursion is a Python loop
over the N = 401 samples, vectorised over the M runs.
"""

from __future__ import annotations

import time
import warnings
from typing import Any

import numpy as np

from filterpy_noisecov import DivergenceWarning, cramer_rao_bound, estimate_threeom, simulate
from filterpy_noisecov.examples import PAPER_TABLE, seed_example

STARTS = (
    ("3-OM(1, 0.5)", 1.0, 0.5, "3-om", "3-OM(1, 0.5)"),
    ("3-OM(2, 2)", 2.0, 2.0, "3-om", "3-OM(2, 2)"),
    ("3-OM(2, 2) slide-literal", 2.0, 2.0, "slide", None),
)


def run(quick: bool = False) -> dict[str, Any]:
    """Seed example rows; ``quick`` uses 300 runs."""
    ex = seed_example()
    n_runs = 300 if quick else ex.n_runs
    z = simulate(ex.model, ex.Q, ex.R, ex.n_samples, x0=ex.x0, P0=ex.P0, n_runs=n_runs, rng=1)
    bound = cramer_rao_bound(ex.model, ex.Q, ex.R, ex.n_samples).variances
    rows = {}
    for label, q0, r0, variant, paper in STARTS:
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DivergenceWarning)
            est = estimate_threeom(ex.model, z, Q0=q0, R0=r0, x0=ex.x0, P0=1.0, variant=variant)  # type: ignore[arg-type]
        seconds = time.perf_counter() - t0
        ok = ~est.diverged
        q, r = est.Q[ok, 0, 0], est.R[ok, 0, 0]
        rows[label] = {
            "seconds": seconds,
            "mean_Q": float(q.mean()),
            "mean_R": float(r.mean()),
            "se_mean_Q": float(q.std(ddof=1) / np.sqrt(q.size)),
            "se_mean_R": float(r.std(ddof=1) / np.sqrt(r.size)),
            "var_Q": float(q.var(ddof=1)),
            "var_R": float(r.var(ddof=1)),
            "var_Q_over_crlb": float(q.var(ddof=1) / bound[0]),
            "var_R_over_crlb": float(r.var(ddof=1) / bound[1]),
            "diverged_runs": int(est.diverged.sum()),
            "paper": None if paper is None else dict(PAPER_TABLE[paper]),
        }
    return {"n_runs": n_runs, "n_samples": ex.n_samples, "crlb": bound.tolist(), "rows": rows}


def markdown(result: dict[str, Any]) -> str:
    """Markdown table of :func:`run`'s result."""
    lines = [
        f"### Seed example, 3-OM, M = {result['n_runs']} runs, N = {result['n_samples']}",
        "",
        "| start | E[Q] | E[R] | var Q | var R | var Q / CRLB | var R / CRLB | paper E[Q] / E[R] "
        "| diverged | time |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, row in result["rows"].items():
        paper = row["paper"]
        paper_text = f"{paper['mean_Q']} / {paper['mean_R']}" if paper else "-"
        lines.append(
            f"| {name} | {row['mean_Q']:.3f} | {row['mean_R']:.3f} | {row['var_Q']:.4f} | "
            f"{row['var_R']:.4f} | {row['var_Q_over_crlb']:.2f} | {row['var_R_over_crlb']:.2f} | "
            f"{paper_text} | {row['diverged_runs']} | {row['seconds']:.2f} s |"
        )
    return "\n".join(lines)
