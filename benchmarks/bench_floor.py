"""Floor: the CM data pass beside minimal references and the hardware floor, idle and busy.

Every row times the package and a minimal reference side by side in this process
(best of ``repeats``), so the ratio holds whatever the machine's speed:

* **floor**: one ``lfilter`` over the log (one pass over the data): no filter of
  the same log can be cheaper.
* **minimal reference**: the innovations as ``p x p`` transfer-function
  ``lfilter`` calls, the lag products with one BLAS call per lag, then either the
  package's own solve from those autocovariances (one long log, as the
  performance issue defines it) or plain least squares on the same design (the
  small problems: no standard errors, no checks).

"Busy" rows run the same calls while every core spins in another process (the
situation of a shared machine or a process pool), with the default BLAS threads
and with one BLAS thread. The pool rows run 100 logs serially and on a
``multiprocessing`` pool of one worker per core (each worker warmed by one estimate
before the timing), with the machine's default allocator and, as a diagnostic, with
glibc's ``MALLOC_MMAP_THRESHOLD_`` and ``MALLOC_TRIM_THRESHOLD_`` raised in the workers'
environment: a fresh process's allocator maps each block of the largest size it has
seen anew, so every task pays page faults for its arrays (counted per task).
"""

from __future__ import annotations

import multiprocessing
import os
import resource
import tempfile
import time
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import scipy.signal
from allocator import DEFAULT, RAISED, environment
from threadpoolctl import threadpool_limits

from filterpy_noisecov import (
    LinearModel,
    NoiseStructure,
    estimate_cm,
    estimate_cm_from_autocovariance,
    innovations,
    simulate,
    steady_state_gain,
    theoretical_autocovariance,
)
from filterpy_noisecov.examples import seed_example
from filterpy_noisecov.exceptions import NoiseCovWarning
from filterpy_noisecov.testing.strategies import build_stable_matrix

DIAGONAL = NoiseStructure(Q="diagonal", R="diagonal")


def _spin() -> None:
    while True:
        pass


@contextmanager
def every_core_busy() -> Iterator[None]:
    """One spinning process per core for the duration of the block."""
    ctx = multiprocessing.get_context("spawn")
    spinners = [ctx.Process(target=_spin, daemon=True) for _ in range(os.cpu_count() or 1)]
    for s in spinners:
        s.start()
    time.sleep(2.0)  # let them start up (imports) and reach the loop
    try:
        yield
    finally:
        for s in spinners:
            s.terminate()
        for s in spinners:
            s.join()


def long_log_model(n: int = 4, p: int = 2) -> tuple[LinearModel, np.ndarray, np.ndarray]:
    """The scale benchmark's random stable model with diagonal Q and R."""
    rng = np.random.default_rng(1)
    H = rng.standard_normal((p, n))
    H /= np.linalg.norm(H, axis=1, keepdims=True)
    model = LinearModel(build_stable_matrix(rng, n, 0.9), H)
    return model, np.diag(rng.uniform(0.1, 1.0, n)), np.diag(rng.uniform(0.2, 1.0, p))


def transfer_functions(model: LinearModel, L: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``e = b(q^-1) / a(q^-1) z`` of the fixed-gain filter, from scipy's ``ss2tf``."""
    Kp = model.F @ L
    Fbar = model.F - Kp @ model.H
    p = model.n_outputs
    numerators = []
    for j in range(p):
        b, a = scipy.signal.ss2tf(Fbar, Kp[:, j : j + 1], -model.H, np.eye(p)[:, j : j + 1])
        numerators.append(b)
    return np.stack(numerators, axis=1), a  # (p, p, n + 1), (n + 1,)


def reference_autocovariance(
    z: np.ndarray, b: np.ndarray, a: np.ndarray, n_lags: int, burn_in: int
) -> np.ndarray:
    """Minimal data pass: ``p^2`` lfilter calls, then one product per lag."""
    p = z.shape[-1]
    e = np.stack(
        [
            sum(scipy.signal.lfilter(b[i, j], a, z[..., j], axis=-1) for j in range(p))
            for i in range(p)
        ],
        axis=-2,
    )[..., burn_in:]  # (..., p, N_d), time last
    n_kept = e.shape[-1]
    C = np.stack(
        [e[..., :, j:] @ np.swapaxes(e[..., :, : n_kept - j], -1, -2) for j in range(n_lags)],
        axis=-3,
    )
    return C / (n_kept - np.arange(n_lags))[:, None, None]


def _relative_difference(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-300))


def long_log(n_samples: int, repeats: int) -> dict[str, Any]:
    """CM on one long log (n = 4, p = 2): package, minimal reference, floor; idle and busy."""
    model, Q, R = long_log_model()
    L = steady_state_gain(model, np.eye(4), np.eye(2)).filter_gain
    z = simulate(model, Q, R, n_samples, rng=2)
    b, a = transfer_functions(model, L)

    def package() -> Any:
        with quiet():
            return estimate_cm(model, z, filter_gain=L, structure=DIAGONAL)

    est = package()
    lags, burn = est.n_lags, est.burn_in

    def reference() -> Any:
        with threadpool_limits(1), quiet():  # the reference at its best: one BLAS thread
            C = reference_autocovariance(z, b, a, lags, burn)
            return estimate_cm_from_autocovariance(
                model, C, filter_gain=L, n_used=n_samples - burn, structure=DIAGONAL
            )

    def floor() -> Any:
        return scipy.signal.lfilter([1.0], [1.0, -0.5], z[:, 0])

    def filter_pass() -> Any:
        return innovations(model, z, filter_gain=L)

    agree = _relative_difference(package().theta, reference().theta)
    rows: dict[str, Any] = {"n_samples": n_samples, "max_relative_difference": agree}

    def package_one_thread() -> Any:
        with threadpool_limits(1):
            return package()

    calls = (package, package_one_thread, reference, floor, filter_pass)
    for label, busy in (("idle", False), ("busy", True)):
        # On a busy machine a call gets a whole core only now and then: three times the
        # rounds give every call the same fair chance of one (a slowdown from BLAS
        # threads waiting for each other, the failure this row is for, shows in every round).
        rounds = 3 * repeats if busy else repeats
        with every_core_busy() if busy else _nothing():
            t_pkg, t_one, t_ref, t_floor, t_pass = best_interleaved(calls, rounds)
        rows[label] = {
            "package_seconds": t_pkg,
            "package_one_blas_thread_seconds": t_one,
            "reference_seconds": t_ref,
            "floor_seconds": t_floor,
            "innovations_seconds": t_pass,
            "vs_reference": t_pkg / t_ref,
            "vs_one_thread": t_pkg / t_one,
            "vs_floor": t_pkg / t_floor,
        }
    return rows


def best_interleaved(calls: tuple[Callable[[], Any], ...], repeats: int) -> list[float]:
    """Best wall time of each call over ``repeats`` rounds that run every call once, so
    that a change in the machine's load during the row affects all of them alike."""
    best = [float("inf")] * len(calls)
    for _ in range(repeats):
        for k, call in enumerate(calls):
            t0 = time.perf_counter()
            call()
            best[k] = min(best[k], time.perf_counter() - t0)
    return best


@contextmanager
def _nothing() -> Iterator[None]:
    yield


@contextmanager
def quiet() -> Iterator[None]:
    """The package's warnings (short logs, boundaries) are not what is timed here."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NoiseCovWarning)
        yield


def _least_squares_reference(
    model: LinearModel, gain: float, n_lags: int
) -> Callable[[np.ndarray], np.ndarray]:
    """Plain least squares on the CM design of a scalar model (columns: Q, R)."""
    L = np.array([[gain]])
    design = np.stack(
        [
            theoretical_autocovariance(model, q, r, filter_gain=L, n_lags=n_lags)[:, 0, 0]
            for q, r in ((1.0, 0.0), (0.0, 1.0))
        ],
        axis=1,
    )
    pinv = np.linalg.pinv(design)
    return lambda C: C[..., 0, 0] @ pinv.T


def small_problems(n_runs: int, repeats: int) -> dict[str, Any]:
    """The seed experiment's CM rows (batched) and one scalar log of 10^5 samples."""
    ex = seed_example()
    z_batch = simulate(ex.model, ex.Q, ex.R, ex.n_samples, x0=ex.x0, P0=ex.P0, n_runs=n_runs, rng=1)
    z_one = simulate(ex.model, ex.Q, ex.R, 10**5, rng=3)
    rows: dict[str, Any] = {}
    for name, z, x0 in (("seed batch", z_batch, ex.x0), ("one log N = 1e5", z_one, None)):
        for gain in (0.2, 0.0):
            L = np.array([[gain]])

            def package(z: np.ndarray = z, L: np.ndarray = L, x0: Any = x0) -> Any:
                with quiet():
                    return estimate_cm(ex.model, z, filter_gain=L, x0=x0, constraint="none")

            est = package()
            lags, burn = est.n_lags, est.burn_in
            b, a = transfer_functions(ex.model, L)
            solve = _least_squares_reference(ex.model, gain, lags)

            def reference(
                z: np.ndarray = z,
                b: Any = b,
                a: Any = a,
                solve: Any = solve,
                cut: Any = (lags, burn),
            ) -> Any:
                return solve(reference_autocovariance(z, b, a, *cut))  # from x0 = 0

            t_pkg, t_ref = best_interleaved((package, reference), repeats)
            rows[f"{name}, K = {gain}"] = {
                "package_seconds": t_pkg,
                "reference_seconds": t_ref,
                "vs_reference": t_pkg / t_ref,
            }
    return rows


def _pool_task(args: tuple[np.ndarray, np.ndarray, np.ndarray, str]) -> tuple[float, int]:
    """One fleet member: read its log from disk, estimate; also the page faults it took."""
    F, H, L, path = args
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    with quiet():
        est = estimate_cm(LinearModel(F, H), np.load(path), filter_gain=L, structure=DIAGONAL)
    return float(est.theta[0]), resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults


def _warm_worker(task: tuple[np.ndarray, np.ndarray, np.ndarray, str]) -> None:
    """Pool initializer: each worker's imports and first-call caches, before the timing."""
    _pool_task(task)


def _pool_row(
    tasks: list[Any], cores: int, rounds: int, variables: dict[str, str | None]
) -> dict[str, Any]:
    """Best of ``rounds`` of the serial loop and of the pool, interleaved, and the page faults
    per task in each (a fresh worker's allocator returns freed blocks to the system)."""
    serial_best = pool_best = float("inf")
    with (
        environment(variables),
        multiprocessing.get_context("spawn").Pool(
            cores, initializer=_warm_worker, initargs=(tasks[0],)
        ) as pool,
    ):
        pool.map(_pool_task, tasks)  # untimed: waits for every worker's start-up and warm-up
        for _ in range(rounds):
            t0 = time.perf_counter()
            serial = [_pool_task(t) for t in tasks]
            serial_best = min(serial_best, time.perf_counter() - t0)
            t0 = time.perf_counter()
            pooled = pool.map(_pool_task, tasks)
            pool_best = min(pool_best, time.perf_counter() - t0)
    assert [s[0] for s in serial] == [p[0] for p in pooled], "pool results differ from serial"
    speedup = serial_best / pool_best
    return {
        "serial_seconds": serial_best,
        "pool_seconds": pool_best,
        "speedup": speedup,
        "efficiency": speedup / cores,
        "serial_faults_per_task": float(np.mean([s[1] for s in serial])),
        "pool_faults_per_task": float(np.mean([p[1] for p in pooled])),
    }


def process_pool(n_logs: int, n_samples: int, rounds: int = 3) -> dict[str, Any]:
    """Throughput of a pool of one worker per core against a serial loop over the same logs
    (a fleet: each log read from its own file, as a worker would), with the machine's
    default allocator settings and, as a diagnostic, with glibc's thresholds raised."""
    model, Q, R = long_log_model()
    L = steady_state_gain(model, np.eye(4), np.eye(2)).filter_gain
    logs = simulate(model, Q, R, n_samples, n_runs=n_logs, rng=5)
    cores = os.cpu_count() or 1
    with tempfile.TemporaryDirectory() as folder:
        tasks = []
        for k, z in enumerate(logs):
            path = os.path.join(folder, f"log{k}.npy")
            np.save(path, z)
            tasks.append((model.F, model.H, L, path))
        rows = {
            "default": _pool_row(tasks, cores, rounds, DEFAULT),
            "allocator": _pool_row(tasks, cores, rounds, RAISED),
        }
    return {"n_logs": n_logs, "n_samples": n_samples, "workers": cores, "rounds": rounds, **rows}


def run(quick: bool = False) -> dict[str, Any]:
    repeats = 2 if quick else 5
    return {
        "long_log": long_log(10**5 if quick else 10**6, repeats),
        "small": small_problems(500 if quick else 10**4, repeats),
        "pool": process_pool(20 if quick else 100, 2000 if quick else 50_000),
    }


def markdown(result: dict[str, Any]) -> str:
    ll = result["long_log"]
    lines = [
        f"### CM, one log (n = 4, p = 2, N = {ll['n_samples']:.0e})",
        "",
        f"Package and reference agree to {ll['max_relative_difference']:.1e} (relative).",
        "",
        "| machine | package (s) | one BLAS thread (s) | reference (s) | floor: one lfilter (s) "
        "| innovations() (s) | vs reference | vs one thread | vs floor |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for label in ("idle", "busy"):
        r = ll[label]
        lines.append(
            f"| {label} | {r['package_seconds']:.4f} | {r['package_one_blas_thread_seconds']:.4f} "
            f"| {r['reference_seconds']:.4f} | {r['floor_seconds']:.4f} "
            f"| {r['innovations_seconds']:.4f} | {r['vs_reference']:.2f}x "
            f"| {r['vs_one_thread']:.2f}x | {r['vs_floor']:.1f}x |"
        )
    lines += ["", "### Small problems (minimal reference: data pass + plain least squares)", ""]
    lines += ["| case | package (ms) | reference (ms) | ratio |", "|---|---|---|---|"]
    for name, r in result["small"].items():
        lines.append(
            f"| {name} | {1e3 * r['package_seconds']:.3g} | {1e3 * r['reference_seconds']:.3g} "
            f"| {r['vs_reference']:.2f}x |"
        )
    pool = result["pool"]
    lines += [
        "",
        f"### Process pool ({pool['n_logs']} logs of N = {pool['n_samples']}, "
        f"{pool['workers']} workers, best of {pool['rounds']})",
        "",
        "| allocator | serial (s) | pool (s) | speed-up | per worker | page faults per task "
        "(serial, pool) |",
        "|---|---|---|---|---|---|",
    ]
    for label, text in (("default", "default"), ("allocator", "glibc thresholds raised")):
        r = pool[label]
        lines.append(
            f"| {text} | {r['serial_seconds']:.3f} | {r['pool_seconds']:.3f} "
            f"| {r['speedup']:.2f}x | {r['efficiency']:.2f} "
            f"| {r['serial_faults_per_task']:.0f}, {r['pool_faults_per_task']:.0f} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    print(markdown(run()))
