"""The CM least-squares design at large n: time and memory of one unconstrained estimate.

Each case runs in a fresh process (so its peak RSS is its own): the model of
``bench_scale._model`` (random stable F, unit-norm rows of H, diagonal Q), the
steady-state gain of the true covariances, N = 10^4 samples, ``estimate_cm``
with ``constraint="none"``. Reported: wall time of the estimate, the traced
peak (``tracemalloc``, a second run) and the process's peak RSS during the estimate
(imports, model and log included; the separate timings after it excluded), the time of the
design build (blocked Stein solves) and of the factorisation shared by the rank
test and the solve, and, for small n, the former complex-Schur kernel's design
build measured in the same process for comparison. The CPU time and the load
average go with each row: on a shared machine the wall time of the
single-thread rows is inflated by the load, their CPU time much less so.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
import resource
import sys
import time
import warnings
from typing import Any

import numpy as np
import scipy.linalg
from bench_cm import peak_memory
from bench_scale import _model
from threadpoolctl import threadpool_limits

from filterpy_noisecov import (
    LinearModel,
    NoiseStructure,
    estimate_cm,
    simulate,
    steady_state_gain,
)
from filterpy_noisecov._autocovariance import AutocovarianceMap
from filterpy_noisecov._identifiability import factored_rank_test
from filterpy_noisecov._linalg import spectral_radius
from filterpy_noisecov._model import resolve_noise_structure
from filterpy_noisecov.estimators._design import lag_zero_block

N_SAMPLES = 10_000


def _old_stein(A: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """The former kernel: complex Schur form, one column at a time over all solutions."""
    T, U = scipy.linalg.schur(A, output="real")
    T, U = scipy.linalg.rsf2csf(T, U)
    n = A.shape[0]
    W = U.conj().T @ rhs @ U
    Y = np.zeros_like(W)
    eye = np.eye(n)
    for j in range(n - 1, -1, -1):
        col = W[:, :, j]
        if j < n - 1:
            col = col + (Y[:, :, j + 1 :] @ T[j, j + 1 :].conj()) @ T.T
        system = eye - np.conj(T[j, j]) * T
        Y[:, :, j] = scipy.linalg.solve_triangular(system, col.T, lower=False).T
    X = (U @ Y @ U.conj().T).real
    return np.asarray(0.5 * (X + np.swapaxes(X, -1, -2)))


def _old_design(mapping: AutocovarianceMap, process: np.ndarray, measurement: np.ndarray) -> Any:
    """The former design build: every Stein solution at once, then one einsum to the lags."""
    model, Kp = mapping.model, mapping.predictor_gain
    sources = np.concatenate([model.G @ process @ model.G.T, Kp @ measurement @ Kp.T])
    P = _old_stein(mapping.closed_loop, sources)
    return np.einsum("jan,knb->kjab", mapping.observability, P @ model.H.T)


def _reset_peak_rss() -> None:
    """Linux keeps a forked process's peak RSS from its parent: start this case's count
    afresh (``/proc/self/clear_refs``, value 5), where the kernel allows it."""
    try:
        with open("/proc/self/clear_refs", "w") as handle:
            handle.write("5")
    except OSError:
        pass


def _status_mib(field: str) -> float:
    """A memory line of ``/proc/self/status`` (``VmHWM``, ``VmRSS``) in MiB, NaN where unknown."""
    try:
        with open("/proc/self/status") as handle:
            for line in handle:
                if line.startswith(f"{field}:"):
                    return float(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def _peak_rss_mib() -> float:
    """Peak resident set size of this process since the last reset (VmHWM), in MiB."""
    peak = _status_mib("VmHWM")
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 if np.isnan(peak) else peak


def _case(
    n: int, p: int, r_structure: str, threads: int | None, old: bool, n_lags: int | None = None
) -> dict[str, Any]:
    """One case, in its own process."""
    warnings.simplefilter("ignore")
    _reset_peak_rss()
    model, Q, R = _model(n, p, n)
    rho = spectral_radius(model.F)
    if rho >= 0.99:  # build_stable_matrix's radius drifts at n = 256: rescale to 0.95
        model = LinearModel(model.F * (0.95 / rho), model.H)
    L = steady_state_gain(model, Q, R).filter_gain
    z = simulate(model, Q, R, N_SAMPLES, rng=3)
    structure = NoiseStructure(Q="diagonal", R=r_structure)
    resolved = resolve_noise_structure(structure, model.n_noise, model.n_outputs)
    with threadpool_limits(threads):

        def estimate() -> Any:
            return estimate_cm(
                model, z, filter_gain=L, structure=structure, constraint="none", n_lags=n_lags
            )

        _reset_peak_rss()  # the estimate's own peak: the model and the log are already held
        rss_before = _status_mib("VmRSS")
        t0, c0 = time.perf_counter(), time.process_time()
        est = estimate()
        seconds, cpu_seconds = time.perf_counter() - t0, time.process_time() - c0
        rss = _peak_rss_mib()  # before the separate timings below build the design again
        mapping = AutocovarianceMap(model, L, est.n_lags)
        t0 = time.perf_counter()
        columns, bounds = mapping.stacked(resolved.Q.basis, resolved.R.basis)
        design_seconds = time.perf_counter() - t0
        t0 = time.perf_counter()
        factored_rank_test(
            columns.T, resolved.names, 1e-9, bounds, symmetric_block=lag_zero_block(p)
        )
        factor_seconds = time.perf_counter() - t0
        old_seconds = None
        if old:
            t0 = time.perf_counter()
            _old_design(mapping, resolved.Q.basis, resolved.R.basis)
            old_seconds = time.perf_counter() - t0
        del columns, bounds
        traced = peak_memory(estimate)
    return {
        "case": f"n = {n}, p = {p}, Q diagonal, R {r_structure}",
        "threads": "1" if threads == 1 else "default",
        "n_parameters": resolved.n_parameters,
        "seconds": seconds,
        "cpu_seconds": cpu_seconds,
        "load_average": os.getloadavg()[0],
        "peak_mib": traced,
        "rss_mib": rss,
        "rss_before_mib": rss_before,
        "design_seconds": design_seconds,
        "factor_seconds": factor_seconds,
        "solve_share": factor_seconds / seconds,
        "old_design_seconds": old_seconds,
    }


def _in_process(*args: Any) -> dict[str, Any]:
    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(1, mp_context=context) as pool:
        return pool.submit(_case, *args).result()


def run(quick: bool = False) -> dict[str, Any]:
    if quick:
        cases = [(16, 8, "full", 1, True), (32, 16, "full", 1, True)]
    else:
        cases = [
            (64, 32, "full", 1, True),
            (64, 32, "full", None, False),
            (128, 64, "diagonal", 1, False),
            (128, 64, "full", 1, False),
            (128, 64, "full", None, False),
            # n_lags = 3 (nu = 2): at n = 256 this F is so non-normal (||F|| = 11 at radius
            # 0.95) that the rank test of the tall observability stack calls it unobservable
            # and the default would be n + 1 = 257 lags (a 12 GiB design).
            (256, 128, "diagonal", 1, False, 3),
        ]
    # Quick mode stays in this process (seconds, not the start-up of fresh interpreters).
    measure = _case if quick else _in_process
    return {"n_samples": N_SAMPLES, "rows": [measure(*case) for case in cases]}


def markdown(result: dict[str, Any]) -> str:
    lines = [
        f"### CM design at large n (N = {result['n_samples']}, unconstrained solve)",
        "",
        "| case | BLAS threads | parameters | estimate (CPU) | load | traced peak | peak RSS "
        "(before) | design build | rank test + QR (share) | former design build |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        old = "-" if r["old_design_seconds"] is None else f"{r['old_design_seconds']:.2f} s"
        lines.append(
            f"| {r['case']} | {r['threads']} | {r['n_parameters']} | {r['seconds']:.2f} s "
            f"({r['cpu_seconds']:.2f} s) | {r['load_average']:.1f} | {r['peak_mib']:.0f} MiB | "
            f"{r['rss_mib']:.0f} MiB ({r['rss_before_mib']:.0f}) | {r['design_seconds']:.2f} s | "
            f"{r['factor_seconds']:.2f} s ({100 * r['solve_share']:.0f} %) | {old} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    print(markdown(run(quick="--quick" in sys.argv)))
