"""3-OM against the hardware floor: the package's recursion next to plain loops.

Rows: (a) the seed Monte Carlo batched (M = 10^4 runs x N = 401 samples) against a plain
batched numpy Kalman filter over the same runs (the floor: the cheapest recursion over
these data) and against a plain numpy version of the same 3-OM recursion; (b) one scalar
log against a Kalman filter over Python floats, in microseconds per sample. Every time
is the best of k runs, with BLAS limited to one thread.

Run ``python -c "import sys; sys.path.insert(0, 'benchmarks'); import floor_threeom as f;
f.main()"`` (``f.main(quick=True)`` for a few seconds).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
from bench_cm import best_time
from threadpoolctl import threadpool_limits  # type: ignore[import-untyped]

from filterpy_noisecov import DivergenceWarning, ShortLogWarning, estimate_threeom, simulate
from filterpy_noisecov.examples import seed_example

__all__ = ["kalman_floats", "kalman_numpy", "main", "markdown", "run", "threeom_numpy"]

Q0, R0, P0 = 1.0, 0.5, 1.0  # the 3-OM(1, 0.5) start of the paper, P0 as in the demo


def best_of(k: int, function: Callable[[], Any]) -> float:
    """The shortest of ``k`` timings of ``function()`` in seconds."""
    return best_time(function, k)[0]


def kalman_numpy(z: np.ndarray, F: float, H: float, Q: float, R: float, x0: float) -> np.ndarray:
    """A plain batched Kalman filter of ``z`` (runs x samples): the filtered states."""
    runs, n_samples = z.shape
    x, P = np.full(runs, x0), np.full(runs, P0)
    for k in range(n_samples):
        K = P * H / (H * P * H + R)
        x, P = F * (x + K * (z[:, k] - H * x)), F * F * (1.0 - K * H) * P + Q
    return x


def kalman_floats(z: list[float], F: float, H: float, Q: float, R: float, x0: float) -> float:
    """The same filter of one log over Python floats: the last state."""
    x, P = x0, P0
    for v in z:
        K = P * H / (H * P * H + R)
        x, P = F * (x + K * (v - H * x)), F * F * (1.0 - K * H) * P + Q
    return x


def threeom_numpy(z: np.ndarray, F: float, H: float, x0: float) -> tuple[np.ndarray, np.ndarray]:
    """The 3-OM recursion of the scalar model in log coordinates, plain numpy over the runs
    (no divergence test): Q and R of each run."""
    runs, n_samples = z.shape
    x, P = np.full(runs, x0), np.full(runs, P0)
    X = [np.zeros(runs), np.zeros(runs)]  # P_xtheta
    M = [np.zeros(runs), np.zeros(runs)]  # third moments
    Pt = [[np.ones(runs), np.zeros(runs)], [np.zeros(runs), np.ones(runs)]]
    t = [np.full(runs, math.log(Q0)), np.full(runs, math.log(R0))]
    R = np.exp(t[1])
    for k in range(n_samples):
        S = H * P * H + R
        Si = 1.0 / S
        K = P * H * Si
        A, e = 1.0 - K * H, z[:, k] - H * x
        Sie = Si * e
        N = [Pt[i][1] * R for i in range(2)]
        G = [H * M[i] * H + N[i] for i in range(2)]
        T = [Si * G[i] for i in range(2)]
        C = [X[i] * H for i in range(2)]
        d = [C[i] * Sie + 0.5 * (Sie * G[i] * Sie - T[i]) for i in range(2)]
        Pt = [[Pt[i][j] - C[i] * Si * C[j] - 0.5 * T[i] * T[j] for j in range(2)] for i in range(2)]
        X = [A * (X[i] + M[i] * Sie * H) - K * N[i] * Sie for i in range(2)]
        M = [A * M[i] * A + K * N[i] * K for i in range(2)]
        x, P = x + K * e, A * P * A + K * R * K
        t = [t[i] + d[i] for i in range(2)]
        Q, R = np.exp(t[0]), np.exp(t[1])
        M = [F * M[i] * F + Pt[i][0] * Q for i in range(2)]
        x, P, X = F * x, F * P * F + Q, [F * X[i] for i in range(2)]
    return Q, R


def _estimate(model: Any, z: np.ndarray, x0: np.ndarray) -> Any:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", (DivergenceWarning, ShortLogWarning))
        return estimate_threeom(model, z, Q0=Q0, R0=R0, x0=x0, P0=P0)


def run(quick: bool = False) -> dict[str, Any]:
    """Rows ``name, seconds, reference, reference_seconds, ratio`` (``quick``: smaller, k=1)."""
    ex = seed_example()
    runs, k = (300, 1) if quick else (ex.n_runs, 3)
    n_single = 500 if quick else 5000
    model, F, H, x0 = ex.model, 0.9, 1.0, float(ex.x0[0])
    z = simulate(model, ex.Q, ex.R, ex.n_samples, x0=ex.x0, P0=ex.P0, n_runs=runs, rng=1)
    z1 = simulate(model, ex.Q, ex.R, n_single, x0=ex.x0, P0=ex.P0, rng=2)
    zb, zl = z[:, :, 0], z1[:, 0].tolist()
    rows = []
    with threadpool_limits(1):
        batched = best_of(k, lambda: _estimate(model, z, ex.x0))
        floor = best_of(k, lambda: kalman_numpy(zb, F, H, Q0, R0, x0))
        plain = best_of(k, lambda: threeom_numpy(zb, F, H, x0))
        single = best_of(k + 4, lambda: _estimate(model, z1, ex.x0)) / n_single
        floats = best_of(k + 4, lambda: kalman_floats(zl, F, H, Q0, R0, x0)) / n_single
    name = f"3-OM batched, {runs} x {ex.n_samples}"
    rows.append(_row(name, batched, "numpy Kalman filter, same runs", floor))
    rows.append(_row(name, batched, "plain numpy 3-OM, same runs", plain))
    rows.append(
        _row(
            f"3-OM one log, N = {n_single} (per sample)",
            single,
            "Kalman filter over floats",
            floats,
        )
    )
    return {"quick": quick, "best_of": k, "rows": rows}


def _row(name: str, seconds: float, reference: str, reference_seconds: float) -> dict[str, Any]:
    return {
        "name": name,
        "seconds": seconds,
        "reference": reference,
        "reference_seconds": reference_seconds,
        "ratio": seconds / reference_seconds,
    }


def _time(seconds: float) -> str:
    return f"{seconds * 1e6:.2f} us" if seconds < 1e-3 else f"{seconds:.3f} s"


def markdown(result: dict[str, Any]) -> str:
    """Markdown table of :func:`run`'s result."""
    lines = [
        f"### 3-OM against the floor (best of {result['best_of']}, one BLAS thread)",
        "",
        "| case | time | reference | reference time | ratio |",
        "|---|---|---|---|---|",
    ]
    for row in result["rows"]:
        lines.append(
            f"| {row['name']} | {_time(row['seconds'])} | {row['reference']} | "
            f"{_time(row['reference_seconds'])} | {row['ratio']:.1f}x |"
        )
    return "\n".join(lines)


def main(quick: bool = False) -> None:
    """Print the table."""
    print(markdown(run(quick)))


if __name__ == "__main__":
    main()
