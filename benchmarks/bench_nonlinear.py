"""Tuning nonlinear filterpy filters: filter passes and wall time per tune, plain and vectorised.

Two systems, each tuned from Q and R 10x off (``tune(..., q_structure="scale")``):

* **pendulum UKF**: a damped pendulum (2 states) with an angle sensor; torque noise on the
  rate (``Q = q G G^T``), k = 2 parameters (the factor on ``kf.Q``, ``R``);
* **radar EKF**: a constant-velocity target (4 states) seen in range and bearing; ``Q`` a
  ``Q_discrete_white_noise`` shape, k = 3 parameters (the factor, diagonal ``R``).

Per row: filter passes (a vectorised pass of many parameter sets counts once; a plain pass
runs filterpy's own ``predict``/``update`` once per set), parameter sets evaluated, wall
time of the whole tune (start, search, curvature, diagnostics) and per pass, and the
estimates against the truth. Beside them, the linear MLE (``estimate_mle``) on the model
linearised along the tuned filter's trajectory (time-varying ``F_k``, ``H_k``; data
simulated from it with the true noise, the same length, start and structure): what the
same problem costs when it is linear. A second table times single passes: plain
(filterpy's loop), vectorised for one and for ``k + 1`` parameter sets, and per set of a
batch of 50. ``--quick``: short logs only.
"""

from __future__ import annotations

import time
import warnings
from typing import Any

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import ExtendedKalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter

from filterpy_noisecov import (
    CovarianceStructure,
    LinearModel,
    NoiseStructure,
    estimate_mle,
    simulate,
    tune,
)
from filterpy_noisecov._nonlinear_pass import ObservedSteps
from filterpy_noisecov.adapters._nonlinear import read_nonlinear_filter
from filterpy_noisecov.examples import pendulum_fx, pendulum_hx, radar_hx, radar_jacobian
from filterpy_noisecov.exceptions import NoiseCovWarning

DT = 0.05
Q_PEND, R_PEND = 2e-3, 4e-3


def pendulum(n_steps: int, rng: np.random.Generator) -> tuple[Any, np.ndarray, dict[str, Any]]:
    x, zs = np.array([1.2, 0.0]), []
    for _ in range(n_steps):
        zs.append(x[:1] + rng.normal(0.0, np.sqrt(R_PEND), 1))
        x = pendulum_fx(x, DT) + np.array([0.0, rng.normal(0.0, np.sqrt(Q_PEND))])
    ukf = UnscentedKalmanFilter(
        2, 1, DT, pendulum_hx, pendulum_fx, MerweScaledSigmaPoints(2, 0.5, 2.0, 1.0)
    )
    ukf.x, ukf.P = np.array([1.2, 0.0]), np.diag([0.01, 0.01])
    ukf.Q, ukf.R = np.diag([0.0, 10 * Q_PEND]), np.array([[R_PEND / 10]])
    return ukf, np.array(zs), {"truth": [0.1, R_PEND], "fns": {}}


F_CV = np.kron(np.eye(2), np.array([[1.0, 1.0], [0.0, 1.0]]))
VAR, R_RANGE, R_BEARING = 0.01, 25.0, 1e-4


def radar(n_steps: int, rng: np.random.Generator) -> tuple[Any, np.ndarray, dict[str, Any]]:
    shape = np.kron(np.eye(2), Q_discrete_white_noise(2, dt=1.0, var=1.0))
    G = np.kron(np.eye(2), np.array([[0.5], [1.0]]))
    x, zs = np.array([6000.0, 2.0, 5000.0, -2.0]), []
    for _ in range(n_steps):
        zs.append(radar_hx(x[None])[0] + rng.normal(0.0, 1.0, 2) * np.sqrt([R_RANGE, R_BEARING]))
        x = F_CV @ x + G @ rng.normal(0.0, np.sqrt(VAR), 2)
    ekf = ExtendedKalmanFilter(dim_x=4, dim_z=2)
    ekf.F = F_CV.copy()
    ekf.x = np.array([6000.0, 2.0, 5000.0, -2.0]).reshape(4, 1)
    ekf.P = np.diag([100.0, 4.0, 100.0, 4.0])
    ekf.Q, ekf.R = VAR * shape / 10, np.diag([R_RANGE, R_BEARING]) * 10
    fns = {"HJacobian": radar_jacobian, "Hx": radar_hx}
    return (
        ekf,
        np.array(zs),
        {"truth": [10.0, R_RANGE, R_BEARING], "fns": fns, "r_structure": "diagonal"},
    )


SYSTEMS = {"pendulum UKF": pendulum, "radar EKF": radar}
#: Parameter sets of the batched-pass timing (a Monte Carlo of many logs, a Hessian stencil).
BATCH_SETS = 50


def _tune(kf: Any, z: np.ndarray, info: dict[str, Any], vectorized: bool) -> dict[str, Any]:
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NoiseCovWarning)
        tuned, report = tune(
            kf,
            z,
            q_structure="scale",
            vectorized=vectorized,
            r_structure=info.get("r_structure", "full"),
            **info["fns"],
        )
    seconds = time.perf_counter() - t0
    est = report.estimate
    return {
        "path": "vectorised" if vectorized else "plain",
        "passes": report.n_passes,
        "evaluations": est.n_evaluations,
        "iterations": int(est.iterations),
        "seconds": seconds,
        "seconds_per_pass": seconds / report.n_passes,
        "start": est.start,
        "entries": np.asarray(est.entries).tolist(),
        "standard_errors": np.asarray(est.standard_errors).tolist(),
        "z_scores": (
            (np.asarray(est.entries) - info["truth"]) / np.asarray(est.standard_errors)
        ).tolist(),
        "tuned": tuned,
    }


def _linear_mle(
    kf: Any, z: np.ndarray, info: dict[str, Any], tuned: Any, rng: np.random.Generator
) -> dict[str, Any]:
    """``estimate_mle`` on the model linearised along the tuned filter's trajectory."""
    nl = read_nonlinear_filter(
        tuned, vectorized=True, **{"HJacobian": None, "Hx": None, **info["fns"]}
    )
    x0 = np.asarray(kf.x, dtype=float).reshape(-1)
    out = nl.run(
        z[None],
        ObservedSteps.of(z),
        x0[None],
        kf.P[None],
        tuned.Q[None],
        tuned.R[None],
        linearise=True,
    )
    lin = out.linearisation
    w, v = np.linalg.eigh(kf.Q)
    keep = w > 1e-12 * w.max()
    G = v[:, keep] * np.sqrt(w[keep])
    model = LinearModel(lin.F[0], lin.H[0], G=G)
    truth = info["truth"]
    R_true = np.diag(truth[1:]) if z.shape[1] > 1 else np.array([[truth[1]]])
    g = G.shape[1]
    z_lin = simulate(model, truth[0] * np.eye(g), R_true, z.shape[0], rng=rng)
    scale = CovarianceStructure.from_basis(np.eye(g)[None], "Q")  # q_structure="scale"
    structure = NoiseStructure(Q=scale, R=info.get("r_structure", "full"))
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NoiseCovWarning)
        est = estimate_mle(
            model,
            z_lin,
            x0=np.zeros(kf.P.shape[0]),
            P0=kf.P,
            Q0=np.eye(g),
            R0=kf.R,
            structure=structure,
            start="guess",
        )
    seconds = time.perf_counter() - t0
    return {
        "path": "linear MLE (linearised model)",
        "passes": int(est.n_evaluations),
        "evaluations": int(est.n_evaluations),
        "iterations": int(est.iterations),
        "seconds": seconds,
        "seconds_per_pass": seconds / max(int(est.n_evaluations), 1),
        "start": "Q0 = kf.Q shape, R0 = kf.R",
        "entries": np.asarray(est.entries).tolist(),
        "standard_errors": np.asarray(est.standard_errors).tolist(),
        "z_scores": ((np.asarray(est.entries) - truth) / np.asarray(est.standard_errors)).tolist(),
    }


def _pass_time(kf: Any, z: np.ndarray, info: dict[str, Any], vectorized: bool, sets: int) -> float:
    """Seconds of one pass over the log for ``sets`` parameter sets (best of 2)."""
    nl = read_nonlinear_filter(
        kf, vectorized=vectorized, **{"HJacobian": None, "Hx": None, **info["fns"]}
    )
    x0 = np.asarray(kf.x, dtype=float).reshape(-1)
    steps = ObservedSteps.of(z)
    rep = (sets, 1, 1)
    best = np.inf
    for _ in range(2):
        t0 = time.perf_counter()
        nl.run(
            np.tile(z[None], (sets, 1, 1)),
            steps,
            np.tile(x0[None], (sets, 1)),
            np.tile(kf.P[None], rep),
            np.tile(kf.Q[None], rep),
            np.tile(kf.R[None], rep),
        )
        best = min(best, time.perf_counter() - t0)
    return best


def run(quick: bool = False) -> dict[str, Any]:
    sizes = [300] if quick else [1000, 10_000]
    plain_max = 300 if quick else 10_000
    rows = []
    passes = []
    for name, make in SYSTEMS.items():
        for n_steps in sizes:
            rng = np.random.default_rng(n_steps)
            kf, z, info = make(n_steps, rng)
            k = len(info["truth"])
            fast = _tune(kf, z, info, True)
            results = [fast]
            if n_steps <= plain_max and (n_steps <= 1000 or name == "pendulum UKF"):
                results.append(_tune(kf, z, info, False))
            results.append(_linear_mle(kf, z, info, fast["tuned"], rng))
            for r in results:
                r.pop("tuned", None)
                rows.append({"system": name, "n_steps": n_steps, "k": k, **r})
            passes.append(
                {
                    "system": name,
                    "n_steps": n_steps,
                    "plain_one_set": _pass_time(kf, z, info, False, 1) if n_steps <= 1000 else None,
                    "vectorised_one_set": _pass_time(kf, z, info, True, 1),
                    "vectorised_k_plus_1_sets": _pass_time(kf, z, info, True, k + 1),
                    "sets": k + 1,
                    "vectorised_batch_sets": BATCH_SETS,
                    "vectorised_batch": _pass_time(kf, z, info, True, BATCH_SETS),
                }
            )
    return {"rows": rows, "passes": passes, "quick": quick}


def markdown(result: dict[str, Any]) -> str:
    lines = [
        "### Tuning a UKF and an EKF from Q, R 10x off (q_structure='scale')",
        "",
        "| system | N | path | passes | sets evaluated | iterations | time | per pass "
        "| start | max abs z vs truth |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        z = max(abs(v) for v in r["z_scores"])
        lines.append(
            f"| {r['system']} | {r['n_steps']} | {r['path']} | {r['passes']} | "
            f"{r['evaluations']} | {r['iterations']} | {r['seconds']:.2f} s | "
            f"{1e3 * r['seconds_per_pass']:.1f} ms | {r['start']} | {z:.2f} |"
        )
    lines += [
        "",
        "### One pass over the log",
        "",
        "| system | N | plain, 1 set | vectorised, 1 set | vectorised, k + 1 sets "
        "| vectorised, per set of a batch of 50 |",
        "|---|---|---|---|---|---|",
    ]
    for p in result["passes"]:
        plain = p["plain_one_set"]
        lines.append(
            f"| {p['system']} | {p['n_steps']} | "
            + (f"{1e3 * plain:.0f} ms" if plain is not None else "-")
            + f" | {1e3 * p['vectorised_one_set']:.0f} ms | "
            f"{1e3 * p['vectorised_k_plus_1_sets']:.0f} ms ({p['sets']} sets) | "
            f"{1e3 * p['vectorised_batch'] / p['vectorised_batch_sets']:.1f} ms |"
        )
    return "\n".join(lines)


if __name__ == "__main__":  # pragma: no cover - run by hand
    import sys

    outcome = run(quick="--quick" in sys.argv)
    print(markdown(outcome))
