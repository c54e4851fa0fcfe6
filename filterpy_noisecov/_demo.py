"""Reproduction of the SYSID 2009 table and slide-17 figure (the ``noisecov demo`` job)."""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ._crlb import cramer_rao_bound
from ._model import NoiseStructure
from ._result import NoiseCovEstimate
from ._simulate import simulate
from .estimators.cm import estimate_cm
from .estimators.threeom import estimate_threeom
from .examples import PAPER_TABLE, seed_example
from .exceptions import DivergenceWarning, IndefiniteEstimateWarning, ShortLogWarning

__all__ = ["NOTES", "ROWS", "Row", "format_seed_table", "plot_slide17", "run_seed_experiment"]

#: Each row: (label, paper row or None, estimator on (model, z, x0)).
Row = tuple[str, str | None, Callable[[Any, np.ndarray, np.ndarray], NoiseCovEstimate]]


def _cm(gain: float) -> Callable[[Any, np.ndarray, np.ndarray], NoiseCovEstimate]:
    def run(model: Any, z: np.ndarray, x0: np.ndarray) -> NoiseCovEstimate:
        with warnings.catch_warnings():  # the table is about the unconstrained spread
            warnings.simplefilter("ignore", IndefiniteEstimateWarning)
            warnings.simplefilter("ignore", ShortLogWarning)
            return estimate_cm(model, z, filter_gain=[[gain]], x0=x0, constraint="none")

    return run


def _threeom(
    q0: float, r0: float, variant: str = "3-om"
) -> Callable[[Any, np.ndarray, np.ndarray], NoiseCovEstimate]:
    def run(model: Any, z: np.ndarray, x0: np.ndarray) -> NoiseCovEstimate:
        with warnings.catch_warnings():  # diverged runs are counted in the table instead,
            warnings.simplefilter("ignore", DivergenceWarning)  # and the spread is the table
            warnings.simplefilter("ignore", ShortLogWarning)
            return estimate_threeom(model, z, Q0=q0, R0=r0, x0=x0, P0=1.0, variant=variant)

    return run


ROWS: tuple[Row, ...] = (
    ("3-OM(1, 0.5)", "3-OM(1, 0.5)", _threeom(1.0, 0.5)),
    ("3-OM(2, 2)", "3-OM(2, 2)", _threeom(2.0, 2.0)),
    ("3-OM(2, 2) slide", None, _threeom(2.0, 2.0, "slide")),
    ("CM(K = 0.2)", "CM(K = 0.2)", _cm(0.2)),
    ("CM(K = 0)", "CM(K = 0)", _cm(0.0)),
)

NOTES = (
    "3-OM: log-variance parameters, P_theta0 = I, x_hat0 = 20, P_x0 = 1; CM: unconstrained least "
    "squares, 2 lags, filter started at 20.",
    "3-OM(2, 2): the full recursion (with the quadratic innovation term) converges near the truth "
    "from (2, 2) as well; it does not reproduce the paper's 1.62 / 0.34, which reflects that "
    "paper's implementation. The update printed in the slides (no quadratic term, row 'slide') "
    "learns only the steady-state gain, i.e. the Q/R ratio, and stays far from the truth: that "
    "is the sensitivity to initial conditions the paper reports.",
)


def run_seed_experiment(
    n_runs: int | None = None,
    rng: int = 2009,
    progress: Callable[[int, int, str], None] | None = None,
) -> dict[str, Any]:
    """Run the paper's Monte Carlo experiment: every row on the same simulated logs.

    Returns
    -------
    dict
        ``rows`` (per method: means, variances, standard errors, timing, the
        paper's numbers), ``crlb`` (Whittle bound at N = 401) and the set-up.
    """
    ex = seed_example()
    runs = ex.n_runs if n_runs is None else int(n_runs)
    t0 = time.perf_counter()
    z = simulate(ex.model, ex.Q, ex.R, ex.n_samples, x0=ex.x0, P0=ex.P0, n_runs=runs, rng=rng)
    sim_seconds = time.perf_counter() - t0
    rows: dict[str, Any] = {}
    for done, (label, paper, run) in enumerate(ROWS):
        if progress is not None:
            progress(done, len(ROWS), label)
        t0 = time.perf_counter()
        est = run(ex.model, z, ex.x0)
        seconds = time.perf_counter() - t0
        q, r = est.Q[:, 0, 0], est.R[:, 0, 0]
        ok = np.isfinite(q) & np.isfinite(r)
        q, r = q[ok], r[ok]
        rows[label] = {
            "mean_Q": float(q.mean()),
            "mean_R": float(r.mean()),
            "var_Q": float(q.var(ddof=1)),
            "var_R": float(r.var(ddof=1)),
            "se_mean_Q": float(q.std(ddof=1) / np.sqrt(q.size)),
            "se_mean_R": float(r.std(ddof=1) / np.sqrt(r.size)),
            "negative_runs": int(np.count_nonzero((q < 0) | (r < 0))),
            "failed_runs": int(np.count_nonzero(~ok)),
            "seconds": seconds,
            "method": est.method,
            "variant": est.variant,
            "paper": None if paper is None else dict(PAPER_TABLE[paper]),
        }
    if progress is not None:
        progress(len(ROWS), len(ROWS), "done")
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
        "notes": list(NOTES),
    }


def format_seed_table(result: dict[str, Any]) -> str:
    """Plain-text table of :func:`run_seed_experiment` next to the paper's numbers."""
    crlb = result["crlb"]
    header = (
        f"{'method':<17} {'E[Q]':>6} {'E[R]':>6} {'var Q':>7} {'var R':>7} {'Q/CRLB':>7} "
        f"{'R/CRLB':>7} | {'paper':>5} {'E[R]':>5} {'var Q':>5} {'var R':>5} | {'time':>6} "
        f"{'failed':>6}"
    )
    lines = [
        f"SYSID 2009 seed example: x[k+1] = 0.9 x[k] + w, z = x + v, Q = 0.5, R = 1, "
        f"N = {result['n_samples']}, M = {result['n_runs']} runs (seed {result['rng']})",
        header,
        "-" * len(header),
    ]
    for name, row in result["rows"].items():
        paper = row["paper"]
        paper_text = (
            " ".join(f"{paper[key]:5.2f}" for key in ("mean_Q", "mean_R", "var_Q", "var_R"))
            if paper
            else f"{'-':>5} {'-':>5} {'-':>5} {'-':>5}"
        )
        lines.append(
            f"{name:<17} {row['mean_Q']:6.3f} {row['mean_R']:6.3f} {row['var_Q']:7.4f} "
            f"{row['var_R']:7.4f} {row['var_Q'] / crlb['var_Q']:7.2f} "
            f"{row['var_R'] / crlb['var_R']:7.2f} | {paper_text} | {row['seconds']:5.2f}s "
            f"{row['failed_runs']:6d}"
        )
    lines.append(
        f"{'true / CRLB':<17} {result['true']['Q']:6.3f} {result['true']['R']:6.3f} "
        f"{crlb['var_Q']:7.4f} {crlb['var_R']:7.4f}"
    )
    se = max(max(r["se_mean_Q"], r["se_mean_R"]) for r in result["rows"].values())
    lines.append(
        f"Standard error of every mean <= {se:.4f}; CRLB: Whittle approximation at N = 401; "
        "'failed': runs a recursion flagged as diverged (left out of the statistics)."
    )
    lines += [f"* {note}" for note in result["notes"]]
    return "\n".join(lines)


def plot_slide17(path: str | Path, *, n_runs: int = 200, rng: int = 2009) -> Path:
    """The slide-17 picture: Q estimate versus time, plain EKF and 3-OM from the same start.

    Start as on the slide: Q0 = 1, P_x0 = P_theta0 = 1, P_xtheta0 = 0.5,
    x_hat0 = 20, R known (= 1), but in log coordinates (theta = log Q): in the
    slide's linear coordinates a quarter of the 3-OM runs drive Q below zero
    early on. One run is drawn thin, the mean over ``n_runs`` runs thick.
    """
    from matplotlib.figure import Figure  # the object API: no global backend change

    ex = seed_example()
    z = simulate(ex.model, ex.Q, ex.R, ex.n_samples, x0=ex.x0, P0=ex.P0, n_runs=n_runs, rng=rng)
    common: dict[str, Any] = {
        "Q0": 1.0,
        "R0": 1.0,
        "x0": ex.x0,
        "P0": 1.0,
        "structure": NoiseStructure(R=[[1.0]]),
        "parametrisation": "log",
        "P_theta0": 1.0,
        "P_xtheta0": 0.5,
        "return_trajectory": True,
    }
    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    steps = np.arange(ex.n_samples)
    for variant, colour, label in (("ekf", "tab:red", "plain EKF"), ("3-om", "tab:blue", "3-OM")):
        with warnings.catch_warnings():  # the EKF learns nothing: that is the figure's point
            warnings.simplefilter("ignore", ShortLogWarning)
            est = estimate_threeom(ex.model, z, variant=variant, **common)
        if est.trajectory is None:  # asked for with return_trajectory=True
            raise RuntimeError("the 3-OM recursion returned no trajectory")
        q = np.exp(est.trajectory.theta[:, :, 0])
        ax.plot(steps, q[0], color=colour, alpha=0.35, lw=0.8)
        ax.plot(
            steps,
            np.nanmean(q, axis=0),
            color=colour,
            lw=2,
            label=f"{label} (mean of {n_runs} runs)",
        )
    ax.axhline(float(ex.Q[0, 0]), color="k", ls="--", lw=1, label="true Q = 0.5")
    ax.set_xlabel("time step k")
    ax.set_ylabel("estimate of Q")
    ax.set_title("Estimating Q: the plain EKF freezes, 3-OM learns (SYSID 2009, slide 17)")
    ax.legend(loc="center right")
    ax.set_ylim(0.0, 1.6)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=120)
    return out
